"""Fig. 7: space-time occupancy of the tunnel by the robots, one panel per protocol.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/fig7_space_time.py --out runs/fig7
    python experiments/fig7_space_time.py --quick --out /tmp/fig7     # seconds
    python -m tunnel_marl.experiments.fig7_space_time --trials 3      # occupancy summed over 3 trials

The paper's Fig. 7 shows, for one trial of each protocol, where the robots are along the
tunnel (x, BL) against time (y, minutes), with the face drawn as a white line: "Robots
start from the Home area (right side) and transit to the Digging area (left side)".
Here each controller (:func:`tunnel_marl.policies.make_policy`) runs ``trials`` growing
tunnels through :func:`tunnel_marl.evaluation.evaluate.evaluate`, whose per-tick recorder
keeps the centre position ``state.x`` of every robot in the tunnel (modes GOING_IN ...
GOING_OUT) after every tick; each is counted in a cell of ``cell_bl`` BL and a time bin
of ``bin_minutes``: ``occupancy[t, c]`` is robot-ticks, summed over the trials, so it sums
to the robot-ticks spent in the tunnel. The x axis runs from the face side (left) to the
entrance and home (right, x = 0). Trial k here is trial k of ``evaluate(protocol, params,
trials, seed)``; every protocol uses the same seed.

Writes into ``--out``: ``fig7.png`` and ``fig7.json`` (config, seed, parameters, the
occupancy grids, the face position per time bin, summary numbers per protocol such as
the fraction of time with 2 or more robots in the tunnel). It measures no finding.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.experiments import common
from tunnel_marl.model import core
from tunnel_marl.model.params import TunnelParams
from tunnel_marl.model.spaces import TUNNEL_MODES
from tunnel_marl.policies import make_policy
from tunnel_marl.util.units import SECONDS_PER_MINUTE

FIGURE = "fig7.png"
DATA = "fig7.json"
_TUNNEL_MODES = np.asarray(TUNNEL_MODES, np.int8)


@dataclass
class Config(common.ScriptConfig):
    """Settings of the space-time plots."""

    out: str = "runs/fig7"
    """Output directory for fig7.png and fig7.json (created if needed)."""
    trials: int = 1
    """Trials per protocol; the occupancy is summed over them (the paper shows one trial)."""
    policies: tuple[str, ...] = common.PROTOCOLS
    """Controllers, one panel each (``tunnel_marl.policies.POLICY_NAMES``)."""
    bin_minutes: float = 1.0
    """Time bin of the occupancy grid, minutes."""
    cell_bl: float = 0.25
    """Space cell of the occupancy grid, BL."""
    params: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides (``--param name=value``); n_robots and trial_duration are
    set by the fields above."""
    progress: bool = True
    """Show a tqdm progress bar over the protocols."""

    QUICK: ClassVar[dict[str, Any]] = {"hours": 0.5}
    """A smoke run of a few seconds: one trial of 0.5 h per protocol (the tunnel grows to ~3 BL)."""


def simulate(params: TunnelParams, protocol: str, trials: int, seed: int) -> dict[str, np.ndarray]:
    """Run ``trials`` tunnels of one protocol through :func:`evaluate`; positions and face per tick.

    Returns ``x`` (T, K, N) float64 robot centres after each tick, NaN when the robot is
    not in the tunnel; ``length`` (T, K) true face position after each tick, BL;
    ``t`` (T,) s, time at the start of each tick; ``robot_ticks_in_tunnel`` (K,) the
    core's own in-tunnel time accounting over dt (robot-ticks); ``mass_g`` (K,).
    """
    K, N, T = int(trials), params.n_robots, params.max_ticks
    x = np.empty((T, K, N))
    length = np.empty((T, K))

    def record(state: core.TunnelState, rows: np.ndarray) -> None:
        tick = state.tick - 1                 # the tick just completed, per row
        x[tick, rows] = np.where(np.isin(state.mode, _TUNNEL_MODES), state.x, np.nan)
        length[tick, rows] = state.length

    result = evaluate(protocol, params, K, int(seed), recorder=record)
    return {"x": x, "length": length, "t": params.dt * np.arange(T),
            "robot_ticks_in_tunnel": np.rint(result.time_in_tunnel.sum(axis=1) / params.dt),
            "mass_g": result.mass_g.copy()}


def occupancy(x: np.ndarray, t: np.ndarray, time_edges: np.ndarray, x_edges: np.ndarray) -> np.ndarray:
    """(n_time_bins, n_cells) int64 robot-ticks: centres ``x`` (T, K, N) binned by tick time and cell.

    NaN entries (robots outside the tunnel) are not counted; ``x_edges`` must cover every
    position in the tunnel (it is checked, so nothing is dropped silently).
    """
    tt = np.broadcast_to(t[:, None, None], x.shape)
    inside = np.isfinite(x)
    xs, ts = x[inside], tt[inside]
    if xs.size and (xs.min() < x_edges[0] or xs.max() >= x_edges[-1]):
        raise ValueError("x_edges do not cover every robot position")
    counts, _, _ = np.histogram2d(ts, xs, bins=(time_edges, x_edges))
    return np.rint(counts).astype(np.int64)


def summarize(sim: dict[str, np.ndarray]) -> dict[str, Any]:
    """Numbers behind one panel: robots in the tunnel per tick, mass and final length."""
    n_in = np.isfinite(sim["x"]).sum(axis=2)           # (T, K)
    return {
        "mean_robots_in_tunnel": float(n_in.mean()),
        "fraction_time_2plus_in_tunnel": float((n_in >= 2).mean()),
        "fraction_time_3plus_in_tunnel": float((n_in >= 3).mean()),
        "fraction_time_empty": float((n_in == 0).mean()),
        "robot_ticks_in_tunnel": int(n_in.sum()),
        "core_robot_ticks_in_tunnel": int(sim["robot_ticks_in_tunnel"].sum()),
        "mass_g": [float(v) for v in sim["mass_g"]],
        "final_length_bl": [float(v) for v in sim["length"][-1]],
    }


def plot(data: dict[str, Any], path: Path) -> None:
    """One heatmap per protocol: x from the face side (left) to home (right), time downwards.

    The colour is the mean number of robot centres in a cell during a time bin
    (robot-ticks / ticks per bin; 1 = one robot there for the whole bin), on a square-root
    scale so that travelling robots show beside stationary ones.
    """
    plt = common.pyplot()
    from matplotlib.colors import PowerNorm

    d = data["data"]
    x_edges = np.asarray(d["x_edges_bl"])
    t_edges = np.asarray(d["time_edges_min"])
    ticks_per_bin = d["bin_minutes"] * SECONDS_PER_MINUTE / data["params"]["dt"]
    panels = d["protocols"]
    dens = {name: np.asarray(p["occupancy"], np.float64) / ticks_per_bin for name, p in panels.items()}
    vmax = max(float(v.max()) for v in dens.values()) or 1.0
    fig, axes = plt.subplots(1, len(panels), figsize=(3.8 * len(panels) + 1.2, 6.2), sharey=True,
                             squeeze=False, layout="constrained")
    mesh = None
    for ax, (name, p) in zip(axes[0], panels.items(), strict=True):
        mesh = ax.pcolormesh(x_edges, t_edges, np.ma.masked_equal(dens[name], 0), cmap="inferno",
                             norm=PowerNorm(0.5, vmin=0.0, vmax=vmax), shading="flat")
        ax.set_facecolor("black")
        for face in np.asarray(p["face_bl"]).T:     # one white line per trial
            ax.step(face, t_edges[1:], where="pre", color="white", lw=1.2)
        ax.set_xlim(x_edges[-1], x_edges[0])        # face side left, home (x = 0) right
        ax.set_ylim(t_edges[-1], t_edges[0])        # time runs downwards
        sm = p["summary"]
        ax.set_title(f"{common.POLICY_LABELS.get(name, name)}\n{sm['fraction_time_2plus_in_tunnel']:.0%} "
                     f"of time with 2+ robots in the tunnel", fontsize=9)
    axes[0][0].set_ylabel("time (min)")
    fig.supxlabel("position along the tunnel, BL (digging area left, entrance and home right)", fontsize=9)
    if mesh is not None:
        fig.colorbar(mesh, ax=axes[0].tolist(), label=f"robots per {d['cell_bl']:g} BL cell, "
                     f"mean over {d['bin_minutes']:g} min")
    common.save_plot(fig, path,
                     f"Fig. 7: {data['trials']} trial(s) x {data['hours']:g} h, {data['params']['n_robots']} "
                     f"robots, seed {data['seed']} (white: tunnel face)", tight=False, fontsize=10)


def main(cfg: Config) -> dict[str, Any]:
    """Simulate each protocol, write fig7.png and fig7.json; returns fig7.json's content."""
    start = time.perf_counter()
    if cfg.trials < 1 or not (cfg.bin_minutes > 0 and cfg.cell_bl > 0):
        raise ValueError("trials must be >= 1 and bin_minutes, cell_bl > 0")
    params = common.model_params(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(cfg.policies)
    if cfg.progress:
        from tqdm.auto import tqdm

        names = tqdm(names, desc="fig7 policies", unit="policy")
    sims = {name: simulate(params, name, cfg.trials, cfg.seed) for name in names}

    bin_s = cfg.bin_minutes * SECONDS_PER_MINUTE
    duration = params.max_ticks * params.dt
    time_edges = bin_s * np.arange(int(math.ceil(duration / bin_s - 1e-9)) + 1)
    x_max = max(float(s["length"].max()) for s in sims.values())
    x_edges = cfg.cell_bl * np.arange(int(math.ceil(x_max / cfg.cell_bl - 1e-9)) + 1)
    # face position at the end of each time bin (after the last tick that starts in the bin)
    last_tick = np.minimum(np.ceil(time_edges[1:] / params.dt - 1e-9).astype(np.int64), params.max_ticks) - 1
    plotted = {
        "bin_minutes": cfg.bin_minutes,
        "cell_bl": cfg.cell_bl,
        "occupancy_unit": "robot-ticks (robot centres in the tunnel, once per tick), summed over trials",
        "time_edges_min": time_edges / SECONDS_PER_MINUTE,
        "x_edges_bl": x_edges,
        "protocols": {name: {"summary": summarize(s),
                             "face_bl": s["length"][last_tick],          # (n_time_bins, trials)
                             "occupancy": occupancy(s["x"], s["t"], time_edges, x_edges)}
                      for name, s in sims.items()},
    }
    data = common.payload("fig7_space_time", FIGURE, cfg, params, {}, plotted, [], 0.0)
    data["policies"] = {name: repr(make_policy(name)) for name in sims}
    plot(data, out / FIGURE)
    data["wall_time_s"] = time.perf_counter() - start
    common.write_json_atomic(out / DATA, data)
    for name, panel in data["data"]["protocols"].items():
        sm = panel["summary"]
        print(f"{name}: mean robots in tunnel {sm['mean_robots_in_tunnel']:.2f}, "
              f"2+ in tunnel {sm['fraction_time_2plus_in_tunnel']:.1%} of the time")
    print(f"wrote {common.final_path(out / FIGURE)} and {common.final_path(out / DATA)} "
          f"in {data['wall_time_s']:.1f} s")
    return data

if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))

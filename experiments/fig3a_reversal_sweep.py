"""Fig. 3A: excavation rate against reversal probability P_r and (fixed) tunnel length.

CleanRL-style single file: the config dataclass below, ``main(cfg)``, and flags::

    python experiments/fig3a_reversal_sweep.py --out runs/fig3a
    python experiments/fig3a_reversal_sweep.py --quick --out /tmp/fig3a   # seconds
    python -m tunnel_marl.experiments.fig3a_reversal_sweep --trials 32 --param jam_exponent=2

The paper swept P_r in its cellular-automaton model over tunnel lengths and found that
the best P_r falls as the tunnel gets longer, steeply below 5 BL, gradually beyond
(§2.3, Fig. 3A); Eq. 1, P_r = alpha sqrt(L0 / (L0 + dL)), is the curve it chose from
that sweep (Fig. 3B). Here the tunnel keeps a fixed length L (``fixed_length``), every
robot always enters (P_e = 1) and, on a contact decision, gives up with its tunnel's
P_r. For each length, all P_r values x trials run as ONE batch of
``len(p_grid) x trials`` tunnels through :func:`tunnel_marl.evaluation.evaluate.evaluate` with
:class:`PerTunnelReversal`, whose P_r is a per-tunnel array: tunnel
``i_p * trials + j`` is trial j of ``p_grid[i_p]``.

Writes into ``--out``: ``fig3a.png`` ((A) heatmap of the mean rate relative to the best
P_r at each length, the best P_r per length with its 95% bootstrap band from finding 7,
Eq. 1 with alpha = 0.6, L0 = 1 overlaid, dL = L - L0; (B) the mean rate against length
for P_r = 0, 0.5, 1 and the best P_r) and ``fig3a.json`` (config, seed, parameters, the
rate per cell and trial under ``data``, finding 7).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from tunnel_marl.evaluation import findings
from tunnel_marl.evaluation.evaluate import evaluate
from tunnel_marl.experiments import common
from tunnel_marl.model.params import TunnelParams
from tunnel_marl.policies import Reversal, ScriptedState, scripted_state
from tunnel_marl.util.units import SECONDS_PER_HOUR

FIGURE = "fig3a.png"
DATA = "fig3a.json"


@dataclass
class Config(common.RunsOnConfig):
    """Settings of the fixed-length reversal-probability sweep."""

    out: str = "runs/fig3a"
    """Output directory for fig3a.png and fig3a.json (created if needed)."""
    seed: int = 0
    """Seed of the run; the batch of length ``lengths[i]`` is evaluated with seed ``seed + i``."""
    trials: int = 200
    """Independent trials per (length, P_r) cell: 200, as every protocol of the report (fewer let
    the bootstrap band of the best P_r pass rises that more trials show beyond noise). The
    default sweep (20 lengths x 11 P_r x 200 trials of 1 h) takes ~10 s on 2 cores."""
    hours: float = 1.0
    """Length of each trial, hours of robot time; the rate is mass / hours."""
    lengths: tuple[float, ...] = tuple(float(v) for v in range(1, 21))
    """Fixed tunnel lengths, BL (``fixed_length``)."""
    p_grid: tuple[float, ...] = tuple(round(0.1 * i, 10) for i in range(11))
    """Reversal probabilities swept at every length."""
    alpha: float = 0.6
    """alpha of the Eq. 1 curve drawn over the heatmap (the paper's value)."""
    L0: float = 1.0
    """L0 of the Eq. 1 curve, BL (the paper's initial tunnel length)."""
    params: dict[str, Any] = field(default_factory=dict)
    """Model parameter overrides (``--param name=value``); n_robots, trial_duration and
    fixed_length are set by the fields above."""
    progress: bool = True
    """Show a tqdm progress bar over the lengths."""

    QUICK: ClassVar[dict[str, Any]] = {"trials": 4, "hours": 0.1, "lengths": (1.0, 2.0, 5.0, 8.0),
                                       "p_grid": (0.0, 0.5, 1.0)}
    """A smoke run of a few seconds: 4 lengths x 3 P_r x 4 trials of 0.1 h."""


# ---------------------------------------------------------------------------
# the controller: always enter, give up with the P_r of the robot's tunnel
# ---------------------------------------------------------------------------
class PerTunnelReversal(Reversal):
    """Batched controller with one reversal probability per tunnel (``p_reverse`` shaped (B,)).

    Entry decisions are always GO (P_e = 1); on a contact decision robot i of tunnel b
    gives up iff ``u < p_reverse[b]`` (Algorithm 1's convention), u from the controller's
    per-trial stream (:class:`~tunnel_marl.policies.Reversal`'s rule, with P_r per tunnel
    in the state, so it also runs compiled). It reads the ``decision`` field only.
    """

    name = "per_tunnel_reversal"

    def __init__(self, p_reverse: np.ndarray) -> None:
        super().__init__()
        p = np.asarray(p_reverse, np.float64)
        if p.ndim != 1 or p.size == 0:
            raise ValueError(f"p_reverse must be a non-empty 1-D array (one P_r per tunnel), "
                             f"got shape {p.shape}")
        if not np.all(np.isfinite(p)) or p.min() < 0.0 or p.max() > 1.0:
            raise ValueError("p_reverse must hold probabilities in [0, 1]")
        self.p_reverse = p

    def initial_state(self, num_envs: int, n_robots: int, seed: int | None = None,
                      trials: np.ndarray | None = None) -> ScriptedState:
        B, N = int(num_envs), int(n_robots)
        if B != self.p_reverse.size:
            raise ValueError(f"the policy holds {self.p_reverse.size} P_r values but was asked for "
                             f"{B} tunnels (evaluate with batch_size = num_trials)")
        return scripted_state(B, N, seed, trials, 0.0, 1.0, self.p_reverse[:, None])

    def __repr__(self) -> str:
        return f"PerTunnelReversal({self.p_reverse.size} tunnels)"


# ---------------------------------------------------------------------------
# the sweep
# ---------------------------------------------------------------------------
def sweep_params(cfg: Config, length: float) -> TunnelParams:
    """Model parameters of the tunnels of one length."""
    return common.model_params(cfg, fixed_length=float(length))


def tunnel_p_reverse(p_grid: np.ndarray, trials: int) -> np.ndarray:
    """(n_P x trials,) P_r per tunnel in a batch; tunnel ``i_p * trials + j`` is trial j of p_grid[i_p]."""
    return np.repeat(np.asarray(p_grid, np.float64), int(trials))


def by_cell(per_tunnel: np.ndarray, n_p: int, trials: int) -> np.ndarray:
    """(n_P, trials) view of a per-tunnel array laid out as :func:`tunnel_p_reverse`."""
    return np.asarray(per_tunnel).reshape(int(n_p), int(trials))


def run_sweep(cfg: Config, threads: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lengths (n_L,), p_grid (n_P,), rate (n_L, n_P, trials) g/h); ``threads`` as in evaluate."""
    lengths = np.asarray(cfg.lengths, np.float64)
    p_grid = np.asarray(cfg.p_grid, np.float64)
    if lengths.size < 2 or p_grid.size < 2 or cfg.trials < 1:
        raise ValueError("the sweep needs >= 2 lengths, >= 2 P_r values and >= 1 trial")
    K = p_grid.size * cfg.trials
    policy = PerTunnelReversal(tunnel_p_reverse(p_grid, cfg.trials))
    rate = np.empty((lengths.size, p_grid.size, cfg.trials))
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=lengths.size, desc="fig3a lengths", unit="length")
    try:
        for i, length in enumerate(lengths):
            r = evaluate(policy, sweep_params(cfg, float(length)), num_trials=K, seed=cfg.seed + i,
                         batch_size=K, record_every=cfg.hours * SECONDS_PER_HOUR, threads=threads,
                         backend=cfg.backend)
            rate[i] = by_cell(r.mass_g / cfg.hours, p_grid.size, cfg.trials)
            if bar is not None:
                bar.set_postfix(L=f"{length:g}", refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return lengths, p_grid, rate


def eq1(lengths: np.ndarray, alpha: float, L0: float) -> np.ndarray:
    """Eq. 1 with dL = L - L0: P_r = alpha sqrt(L0 / (L0 + dL)) = alpha sqrt(L0 / L)."""
    return alpha * np.sqrt(L0 / np.asarray(lengths, np.float64))   # Eq. 1


def plot(data: dict[str, Any], path: Path) -> None:
    """(A) heatmap of the mean rate relative to the best P_r at each length, with the best P_r,
    its 95% bootstrap band and Eq. 1; (B) the mean rate against length for a few P_r."""
    plt = common.pyplot()
    d = data["data"]
    lengths = np.asarray(d["lengths_bl"])
    p_grid = np.asarray(d["p_grid"])
    mean = np.asarray(d["rate_mean_g_per_h"])
    best = np.asarray(d["best_p_reverse"])
    band = np.asarray(d["best_ci95"])
    fig, (ax, ax_b) = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [1.45, 1]})
    relative = mean / np.maximum(mean.max(axis=1, keepdims=True), 1e-12)
    mesh = ax.pcolormesh(lengths, p_grid, relative.T, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="mean rate / best mean rate at that length")
    ax.fill_between(lengths, band[:, 0], band[:, 1], color="white", alpha=0.3, linewidth=0,
                    label="best P_r, 95% bootstrap band")
    ax.plot(lengths, best, "o", color="white", mec="black", ms=5, label="best P_r (highest mean rate)")
    curve = np.linspace(lengths.min(), lengths.max(), 200)
    alpha, L0 = d["eq1"]["alpha"], d["eq1"]["L0"]
    ax.plot(curve, eq1(curve, alpha, L0), "--", color="red", lw=1.5,
            label=f"Eq. 1: P_r = {alpha:g} sqrt({L0:g} / L)")
    ax.set_xlabel("tunnel length L (BL, fixed)")
    ax.set_ylabel("reversal probability P_r")
    ax.set_ylim(p_grid.min() - 0.05, p_grid.max() + 0.05)
    ax.set_title("A. excavation rate relative to the best P_r per length", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.7)

    shown = sorted({0, p_grid.size // 2, p_grid.size - 1})
    colors = plt.get_cmap("coolwarm")(np.linspace(0.0, 1.0, len(shown)))
    for k, color in zip(shown, colors, strict=True):
        ax_b.plot(lengths, mean[:, k], "-o", ms=3, color=color, label=f"P_r = {p_grid[k]:g}")
    ax_b.plot(lengths, mean.max(axis=1), "k--", lw=1, label="max over P_r")
    ax_b.set_yscale("log")
    ax_b.set_xlabel("tunnel length L (BL, fixed)")
    ax_b.set_ylabel(f"excavation rate (g/h), mean of {data['trials']} trials")
    ax_b.set_title("B. excavation rate", fontsize=10)
    ax_b.grid(alpha=0.3, which="both")
    ax_b.legend(fontsize=8)
    common.save_plot(fig, path,
                     f"Fig. 3A: fixed-length tunnels, {data['trials']} trials x {data['hours']:g} h per "
                     f"cell, {data['params']['n_robots']} robots, seed {data['seed']}", fontsize=11)


def _rises(numbers: dict[str, Any]) -> list[tuple[float, float]]:
    """Finding 7's rises, (shorter, longer) length pairs, from its numbers (lists after a JSON trip)."""
    return [(float(a), float(c)) for a, c in numbers["rises"]]


def mid_band_reason(lengths: np.ndarray, p_grid: np.ndarray, rate: np.ndarray) -> str:
    """Why the best P_r near 10 BL lies outside finding 7's band, from the rates (n_L, n_P, trials):
    the best cell against the best cell in the band, their difference with its 95% CI
    (:func:`tunnel_marl.evaluation.findings.diff_ci`; the cells are independent trials), and where
    the best P_r leaves the band on the way there."""
    i = int(np.argmin(np.abs(lengths - findings.MID_BL)))
    lo, hi = findings.MID_P
    means = rate[i].mean(axis=1)
    best = int(np.argmax(means))
    band = np.flatnonzero((p_grid >= lo - 1e-9) & (p_grid <= hi + 1e-9))
    if band.size == 0:
        return f"no P_r of the grid lies in [{lo:g}, {hi:g}]."
    alt = int(band[np.argmax(means[band])])
    diff, half = findings.diff_ci(rate[i, best], rate[i, alt])
    noise = "beyond noise" if diff > half else "within noise"
    tops = p_grid[np.argmax(rate.mean(axis=2), axis=1)]
    side = tops > hi if p_grid[best] > hi else tops < lo
    run = i
    while run > 0 and side[run - 1]:
        run -= 1
    where = (f"; the best P_r is outside the band from {lengths[run]:g} BL on "
             f"({tops[run - 1]:.1f} at {lengths[run - 1]:g} BL, {tops[run]:.1f} at {lengths[run]:g} BL)"
             if run > 0 else "")
    return (f"at {lengths[i]:g} BL the best P_r, {p_grid[best]:.1f}, digs {means[best]:.0f} g/h, and the "
            f"best P_r in the band, {p_grid[alt]:.1f}, digs {means[alt]:.0f} g/h, "
            f"{diff:.0f} ± {half:.0f} g/h less (95% CI, {noise}){where}.")


def rise_reason(lengths: np.ndarray, p_grid: np.ndarray, rate: np.ndarray, rise: tuple[float, float]) -> str:
    """Why finding 7 sees its best P_r rise from the shorter length a to the longer length c of ``rise``
    (a, c), from the rates (n_L, n_P, trials): at each of the two lengths, what its best P_r digs
    against the other length's best P_r, with the difference's 95% CI."""
    ia = int(np.argmin(np.abs(lengths - rise[0])))
    ic = int(np.argmin(np.abs(lengths - rise[1])))
    pa = int(np.argmax(rate[ia].mean(axis=1)))
    pc = int(np.argmax(rate[ic].mean(axis=1)))
    parts = []
    for i, own, other in ((ia, pa, pc), (ic, pc, pa)):
        d, h = findings.diff_ci(rate[i, own], rate[i, other])
        parts.append(f"at {lengths[i]:g} BL P_r {p_grid[own]:.1f} digs {rate[i, own].mean():.0f} g/h, "
                     f"{d:.0f} ± {h:.0f} g/h more than {p_grid[other]:.1f} ({rate[i, other].mean():.0f} g/h)")
    return "; ".join(parts) + "."


def miss_reason(numbers: dict[str, Any], rates: tuple[np.ndarray, np.ndarray, np.ndarray]) -> str:
    """Why finding 7 misses, from its numbers and the sweep's (lengths, P_r grid, rates): each of its
    parts that fails, the first rise with :func:`rise_reason`'s measured rates. "" when it holds."""
    parts = []
    if not numbers["short_holds"]:
        parts.append(f"the best P_r near {findings.SHORT_BL:g} BL is below {findings.SHORT_MIN_P:g}")
    if not numbers["long_holds"]:
        parts.append(f"the best P_r near {findings.LONG_BL:g} BL is above {findings.LONG_MAX_P:g}")
    rises = _rises(numbers)
    if rises:
        a, c = rises[0]
        more = f" ({len(rises)} rises in all)" if len(rises) > 1 else ""
        parts.append(f"the best P_r rises from {a:g} to {c:g} BL beyond noise{more}: "
                     f"{rise_reason(*rates, rises[0])}")
    if not numbers["falls_beyond_noise"]:
        parts.append("the best P_r of the two longest lengths is not below that of the two shortest "
                     "beyond noise")
    if numbers["valleys_at"]:
        parts.append("a mix of P_r digs less than both sides at " +
                     ", ".join(f"{v:g}" for v in numbers["valleys_at"]) + " BL")
    text = "; ".join(parts)
    return text[:1].upper() + text[1:]


def shape_table(numbers: dict[str, Any], drop_prob: float, alpha: float, L0: float,
                rates: tuple[np.ndarray, np.ndarray, np.ndarray]) -> str:
    """The checks of finding 7 and the shape of Fig. 3A (from finding 7's numbers) as a markdown
    table, with the measured reasons of a rise (:func:`rise_reason`, the first) and of a miss of
    the 10 BL band (:func:`mid_band_reason`), both of ``rates``: the sweep's lengths, P_r grid and
    rates; then the best P_r per length beside Eq. 1, and what pellet loss the
    tunnels had."""
    lengths = np.asarray(numbers["lengths"], np.float64)
    best = np.asarray(numbers["best_p_reverse"], np.float64)

    def at(target: float) -> tuple[float, float]:
        i = int(np.argmin(np.abs(lengths - target)))
        return float(lengths[i]), float(best[i])

    (l2, b2), (l10, b10), (l15, b15) = at(findings.SHORT_BL), at(findings.MID_BL), at(findings.LONG_BL)
    lo, hi = findings.MID_P
    dips = numbers["valleys_at"]
    rises = _rises(numbers)
    rows = [
        ("the rate is single-peaked in P_r at every length (no mix worse than both sides beyond noise)",
         "single-peaked" if not dips else "a valley at " + ", ".join(f"{v:g}" for v in dips) + " BL",
         not dips),
        (f"best P_r >= {findings.SHORT_MIN_P:g} near {findings.SHORT_BL:g} BL", f"{b2:.1f} at {l2:g} BL",
         bool(numbers["short_holds"])),
        (f"best P_r in [{lo:g}, {hi:g}] near {findings.MID_BL:g} BL", f"{b10:.1f} at {l10:g} BL",
         bool(numbers["mid_holds"])),
        (f"best P_r <= {findings.LONG_MAX_P:g} near {findings.LONG_BL:g} BL", f"{b15:.1f} at {l15:g} BL",
         bool(numbers["long_holds"])),
        ("it does not rise with length beyond noise (no best P_r above the 95% band of a shorter length's)",
         "no rise" if not rises else ", ".join(f"{a:g} -> {c:g} BL" for a, c in rises), not rises),
        ("it falls beyond noise (the bands of the two longest lengths lie below those of the two shortest)",
         "falls" if numbers["falls_beyond_noise"] else "no fall beyond noise",
         bool(numbers["falls_beyond_noise"])),
        ("it falls faster per BL below 5 BL than beyond",
         f"{numbers['slope_below_5']:+.3f}/BL up to 5 BL, {numbers['slope_above_5']:+.3f}/BL beyond",
         bool(numbers["steeper_below_5"])),
    ]
    lines = ["Shape of Fig. 3A (the checks of `tunnel_marl.evaluation.findings.finding_7`):", "",
             "| check | simulator | holds |", "|---|---|:---:|"]
    lines += [f"| {a} | {b} | {'✓' if c else '✗'} |" for a, b, c in rows]
    if rises:
        lines += ["", f"Why the best P_r rises from {rises[0][0]:g} to {rises[0][1]:g} BL: "
                      f"{rise_reason(*rates, rises[0])}"]
    if not numbers["mid_holds"]:
        lines += ["", f"Why the {findings.MID_BL:g} BL check misses: {mid_band_reason(*rates)}"]
    eq = eq1(lengths, alpha, L0)
    lines += ["", f"Best P_r per length beside Eq. 1 (P_r = {alpha:g} sqrt({L0:g} / L)); RMS distance "
                  f"{numbers['eq1_rms']:.2f}, largest {numbers['eq1_max']:.2f}, over the lengths where P_r "
                  "makes a difference:", "",
              "| L (BL) | " + " | ".join(f"{v:g}" for v in lengths) + " |",
              "|---|" + "---:|" * lengths.size,
              "| best P_r | " + " | ".join(f"{v:.1f}" for v in best) + " |",
              "| Eq. 1 | " + " | ".join(f"{v:.2f}" for v in eq) + " |", ""]
    off = " (off): what the sweep shows is carried by the time that collisions cost, not by lost pellets."
    lines.append(f"Pellet loss in these tunnels: drop_prob = {drop_prob:g}{off if drop_prob == 0 else '.'}")
    return "\n".join(lines)


def main(cfg: Config) -> dict[str, Any]:
    """Run the sweep, write fig3a.png and fig3a.json; returns fig3a.json's content."""
    start = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    lengths, p_grid, rate = run_sweep(cfg)
    f7 = findings.finding_7(lengths, p_grid, rate)
    ddof = 1 if cfg.trials > 1 else 0
    plotted = {
        "lengths_bl": lengths,
        "p_grid": p_grid,
        "rate_unit": "g/h (mass at the end of the trial / hours)",
        "rate_g_per_h": rate,                               # (n_lengths, n_p, trials)
        "rate_mean_g_per_h": rate.mean(axis=2),
        "rate_sd_g_per_h": rate.std(axis=2, ddof=ddof),
        "best_p_reverse": f7.numbers["best_p_reverse"],
        "best_ci95": f7.numbers["best_ci95"],
        "eq1": {"alpha": cfg.alpha, "L0": cfg.L0, "p_reverse": eq1(lengths, cfg.alpha, cfg.L0)},
    }
    params = sweep_params(cfg, float(lengths[0])).replace(fixed_length=None)   # fixed_length: swept
    data = common.payload("fig3a_reversal_sweep", FIGURE, cfg, params, {}, plotted, [f7], 0.0)
    data["policies"] = {PerTunnelReversal.name: "always enter; give up on contact with the tunnel's P_r"}
    data["params_note"] = "fixed_length takes each value of data.lengths_bl"
    data["table"] = shape_table(f7.numbers, params.drop_prob, cfg.alpha, cfg.L0, (lengths, p_grid, rate))
    if not f7.holds:   # the report lists it under "Why the misses"
        data["explanations"] = {7: miss_reason(f7.numbers, (lengths, p_grid, rate))}
    plot(data, out / FIGURE)
    return common.finish_figure(data, out, FIGURE, DATA, [f7], start)

if __name__ == "__main__":
    common.run_main(main, common.parse_config(Config, __doc__))

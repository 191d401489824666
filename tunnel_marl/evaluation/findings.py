"""The paper's findings (the calibration targets of MODEL.md) and how each is measured.

Every check reads simulator output only (``EvalResult`` objects or sweep arrays) and
returns a :class:`Measured`: the simulator's value with a 95% confidence interval over
trials, the paper's value, and whether the finding holds. A direction "holds" when the
95% confidence interval of the difference excludes zero (beyond seed-to-seed noise); a
number "holds" when the simulator's mean lands inside the stated tolerance around the
paper's value. Nothing here knows the targets' answers: the tolerances are the
statement of what "near" means, written once, before looking at any run.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from tunnel_marl.evaluation.evaluate import EvalResult
from tunnel_marl.evaluation.metrics import mean_ci95
from tunnel_marl.util.formatting import format_ci
from tunnel_marl.util.outputs import jsonable


@dataclass(frozen=True)
class Finding:
    """One row of the MODEL.md findings table."""

    id: int
    statement: str
    source: str
    paper: str


FINDINGS: dict[int, Finding] = {f.id: f for f in (
    Finding(1, "Excavated mass at 3 h: Adaptive > Reversal > Active", "Fig. 6, §4",
            "Adaptive > Reversal > Active"),
    Finding(2, "All protocols excavate alike early on, then diverge as the tunnel grows", "Fig. 6A",
            "alike early, diverging later"),
    Finding(3, "The Adaptive trials reach about 10 BL or more (2700 g gives 10 BL)", "Fig. 4",
            ">= ~10 BL"),
    Finding(4, "Time outside the tunnel: ~40% for Active and Reversal, a bit more for Adaptive, "
               "with a wider spread across robots", "Fig. 8A", "~0.40; Adaptive a bit more, wider"),
    Finding(5, "Time in contact while in the tunnel: above 15% for Active and Reversal, ~5% for Adaptive",
            "Fig. 8B", "> 0.15; Adaptive ~0.05"),
    Finding(6, "Workload Gini: ~0.06 for Reversal; ~0.3 for Adaptive once the tunnel is long", "Fig. 9",
            "Reversal ~0.06; Adaptive ~0.3"),
    Finding(7, "Fixed length: the best reversal probability falls as the tunnel gets longer, "
               "steeply below 5 BL, gradually beyond; the rate is single-peaked in P_r", "Fig. 3A",
            "falling; >= 0.6 at 2 BL, <= 0.4 at 15 BL; one peak"),
    Finding(8, "Adaptive traces: length estimates track the true length; P_r follows Eq. 1; "
               "P_e starts equal and spreads", "Fig. 5", "tracks; Eq. 1; spreads"),
)}

# tolerances for "lands near the paper's number"
OUTSIDE_TARGET, OUTSIDE_TOL = 0.40, 0.08
CONTACT_MIN = 0.15
ADAPTIVE_CONTACT_TARGET, ADAPTIVE_CONTACT_TOL = 0.05, 0.04
GINI_REVERSAL_TARGET, GINI_REVERSAL_TOL = 0.06, 0.04
GINI_ADAPTIVE_TARGET, GINI_ADAPTIVE_TOL = 0.30, 0.10
LENGTH_TARGET = 9.5        # "about 10 BL or more"
EARLY_HOURS = 0.5          # "early on": the first half hour, while the tunnel is 1-3 BL
EARLY_SPREAD = 0.10        # alike early: protocol means within 10% of each other


@dataclass
class Measured:
    """A finding as measured in the simulator."""

    finding: Finding
    value: str
    holds: bool
    numbers: dict[str, Any] = field(default_factory=dict)
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.finding.id, "statement": self.finding.statement, "source": self.finding.source,
                "paper": self.finding.paper, "value": self.value, "holds": bool(self.holds),
                "numbers": jsonable(self.numbers), "note": self.note}


def ci(values: np.ndarray) -> tuple[float, float]:
    """(mean, 95% half-width) over trials."""
    m, h = mean_ci95(np.asarray(values, np.float64).ravel())
    return float(m), float(h)


def fmt(values: np.ndarray, digits: int = 2) -> str:
    return format_ci(*ci(values), digits)


def diff_ci(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Mean of a minus mean of b, with a 95% half-width (independent trials, normal approximation)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size) if min(a.size, b.size) > 1 else math.inf
    return float(a.mean() - b.mean()), 1.96 * se


def _mass_at(result: EvalResult, hours: float) -> np.ndarray:
    """(K,) mass at the record time nearest ``hours``."""
    k = int(np.argmin(np.abs(result.times - hours * 3600.0)))
    return result.mass[:, k]


# ---------------------------------------------------------------------------
# findings 1-6 and 8 from the three protocols on a growing tunnel
# ---------------------------------------------------------------------------
def finding_1(results: dict[str, EvalResult]) -> Measured:
    act, rev, ada = (results[p].mass_g for p in ("active", "reversal", "adaptive"))
    d_ra, h_ra = diff_ci(rev, act)
    d_ar, h_ar = diff_ci(ada, rev)
    holds = (d_ra - h_ra > 0) and (d_ar - h_ar > 0)
    value = (f"Active {fmt(act, 0)} g, Reversal {fmt(rev, 0)} g, Adaptive {fmt(ada, 0)} g; "
             f"Rev-Act {d_ra:+.0f} ± {h_ra:.0f}, Ada-Rev {d_ar:+.0f} ± {h_ar:.0f}")
    return Measured(FINDINGS[1], value, holds, {"active": ci(act), "reversal": ci(rev), "adaptive": ci(ada),
                                                "reversal_minus_active": (d_ra, h_ra),
                                                "adaptive_minus_reversal": (d_ar, h_ar)})


def finding_2(results: dict[str, EvalResult]) -> Measured:
    early = {p: _mass_at(r, EARLY_HOURS) for p, r in results.items()}
    final = {p: r.mass_g for p, r in results.items()}
    e_means = np.array([v.mean() for v in early.values()])
    f_means = np.array([v.mean() for v in final.values()])
    e_spread = float((e_means.max() - e_means.min()) / max(e_means.mean(), 1e-9))
    f_spread = float((f_means.max() - f_means.min()) / max(f_means.mean(), 1e-9))
    holds = e_spread <= EARLY_SPREAD and f_spread > e_spread
    value = (f"spread of protocol means {e_spread:.1%} at {EARLY_HOURS:g} h, {f_spread:.1%} at the end")
    early_means = dict(zip(early, e_means.tolist(), strict=True))
    return Measured(FINDINGS[2], value, holds, {"early_spread": e_spread, "final_spread": f_spread,
                                                "early_means": early_means})


def finding_3(results: dict[str, EvalResult]) -> Measured:
    length = results["adaptive"].tunnel_length_bl
    mass = results["adaptive"].mass_g
    m, _ = ci(length)
    holds = m >= LENGTH_TARGET
    value = f"Adaptive final length {fmt(length, 1)} BL ({fmt(mass, 0)} g)"
    return Measured(FINDINGS[3], value, holds, {"length": ci(length), "mass": ci(mass)})


def finding_4(results: dict[str, EvalResult]) -> Measured:
    out = {p: results[p].fraction_outside for p in ("active", "reversal", "adaptive")}
    means = {p: ci(v.mean(axis=1)) for p, v in out.items()}
    spread = {p: float(np.mean(v.std(axis=1))) for p, v in out.items()}   # across robots, per trial
    near = all(abs(means[p][0] - OUTSIDE_TARGET) <= OUTSIDE_TOL for p in ("active", "reversal"))
    more = means["adaptive"][0] > max(means["active"][0], means["reversal"][0])
    wider = spread["adaptive"] > max(spread["active"], spread["reversal"])
    holds = near and more and wider
    value = "; ".join(f"{p} {means[p][0]:.2f} ± {means[p][1]:.2f} (sd across robots {spread[p]:.3f})"
                      for p in out)
    return Measured(FINDINGS[4], value, holds, {"mean": means, "spread_across_robots": spread,
                                                "near_0.40": near, "adaptive_more": more,
                                                "adaptive_wider": wider})


def finding_5(results: dict[str, EvalResult]) -> Measured:
    c = {p: results[p].fraction_contact.mean(axis=1) for p in ("active", "reversal", "adaptive")}
    means = {p: ci(v) for p, v in c.items()}
    above = all(means[p][0] > CONTACT_MIN for p in ("active", "reversal"))
    near = abs(means["adaptive"][0] - ADAPTIVE_CONTACT_TARGET) <= ADAPTIVE_CONTACT_TOL
    holds = above and near
    value = "; ".join(f"{p} {means[p][0]:.3f} ± {means[p][1]:.3f}" for p in c)
    return Measured(FINDINGS[5], value, holds, {"mean": means, "active_reversal_above_0.15": above,
                                                "adaptive_near_0.05": near})


def finding_6(results: dict[str, EvalResult]) -> Measured:
    g_rev = results["reversal"].gini_trips
    g_ada_last = results["adaptive"].gini_trips_per_hour[:, -1]
    m_rev, _ = ci(g_rev)
    m_ada, _ = ci(g_ada_last)
    near_rev = abs(m_rev - GINI_REVERSAL_TARGET) <= GINI_REVERSAL_TOL
    near_ada = abs(m_ada - GINI_ADAPTIVE_TARGET) <= GINI_ADAPTIVE_TOL
    holds = near_rev and near_ada
    per_hour = {p: [ci(g) for g in results[p].gini_trips_per_hour.T] for p in ("reversal", "adaptive")}
    value = f"Reversal {fmt(g_rev, 3)} (whole trial); Adaptive {fmt(g_ada_last, 3)} (last hour)"
    return Measured(FINDINGS[6], value, holds, {"reversal": ci(g_rev), "adaptive_last_hour": ci(g_ada_last),
                                                "per_hour": per_hour})


def finding_8(result: EvalResult, alpha: float = 0.6, L0: float = 1.0) -> Measured:
    """Adaptive traces: estimate vs true length, P_r vs Eq. 1 of the estimate, spread of P_e."""
    tr = result.traces
    if tr is None:
        raise ValueError("finding 8 needs an Adaptive evaluation with traces")
    est, pr, pe = tr["length_estimate"], tr["p_reverse"], tr["p_enter"]    # (K, T, N)
    true = result.length[:, :, None]
    late = result.times >= 3600.0
    rel_err = np.abs(est[:, late] - true[:, late]) / true[:, late]
    err = rel_err.mean(axis=(1, 2))                                        # per trial
    eq1 = alpha * np.sqrt(L0 / (L0 + np.maximum(est - L0, 0.0)))
    eq1_dev = float(np.abs(pr - eq1).max())
    spread_start = pe[:, 0].std(axis=1)
    spread_end = pe[:, -1].std(axis=1)
    d, h = diff_ci(spread_end, spread_start)
    tracks = ci(err)[0] <= 0.25
    holds = tracks and eq1_dev < 1e-9 and d - h > 0
    value = (f"mean relative error of L(k) after 1 h {fmt(err, 3)}; max |P_r - Eq. 1| {eq1_dev:.1e}; "
             f"P_e sd across robots {spread_start.mean():.3f} at start, {fmt(spread_end, 3)} at the end")
    return Measured(FINDINGS[8], value, holds, {"relative_error": ci(err), "eq1_max_dev": eq1_dev,
                                                "pe_spread_start": ci(spread_start),
                                                "pe_spread_end": ci(spread_end)},
                    note="the estimate lags the grab by the trip home (updates are applied at home)")


# ---------------------------------------------------------------------------
# finding 7 from the fixed-length sweep
# ---------------------------------------------------------------------------
SHORT_BL, SHORT_MIN_P = 2.0, 0.6   # finding 7: the best P_r is at least 0.6 at 2 BL ...
LONG_BL, LONG_MAX_P = 15.0, 0.4    # ... and at most 0.4 at 15 BL, and does not rise with length
MID_BL, MID_P = 10.0, (0.1, 0.5)   # the shape of Fig. 3A: low but not zero at 10 BL ("low ... for long")


def valleys(mean: np.ndarray, half: np.ndarray) -> list[tuple[int, int, int]]:
    """(i, j, k) with i < j < k where the mean rate at j is below both the rates at i and k beyond
    noise (by more than the sum of j's 95% half-width and the larger of i's and k's): a mix of P_r
    worse than two choices on either side of it, so the rate is not single-peaked in P_r."""
    out = []
    n = mean.size
    for j in range(1, n - 1):
        i = int(np.argmax(mean[:j]))
        k = j + 1 + int(np.argmax(mean[j + 1:]))
        if min(mean[i], mean[k]) - mean[j] > half[j] + max(half[i], half[k]):
            out.append((i, j, k))
    return out


def finding_7(lengths: np.ndarray, p_reverse: np.ndarray, rate: np.ndarray, alpha: float = 0.6,
              L0: float = 1.0) -> Measured:
    """``rate`` (n_lengths, n_p, K): excavation rate per trial. Best P_r per length and its trend.

    The best P_r of a length is the P_r with the highest mean rate; its 95% band is the
    2.5-97.5 percentiles of that argmax over 200 bootstrap resamples of the trials. Lengths
    where P_r makes no difference beyond noise (the spread of the mean rates over P_r is
    below two 95% half-widths, e.g. a 1 BL tunnel that holds one robot) have no meaningful
    best P_r and are left out of the trend. Holds when (a) the best P_r is at least 0.6 at
    the swept length nearest 2 BL and at most 0.4 at the one nearest 15 BL, (b) it does not
    rise with length beyond noise (no length's best P_r is above the band of a shorter
    length's), and (c) it falls beyond noise (the bands of the two longest lengths lie below
    those of the two shortest), and (d) at every length the mean rate is single-peaked in P_r
    (no :func:`valleys`: "high to medium reversal probabilities give the highest excavation rate
    for short tunnels, while low reversal probabilities give the highest excavation rates for long
    tunnels", §2.3). The shape of Fig. 3A is measured and reported beside it
    (``shape_holds``): (a) and (d), the best P_r between 0.1 and 0.5 at the length nearest 10 BL,
    and a fall steeper per BL below 5 BL than above; and how far the best P_r lies from Eq. 1,
    alpha sqrt(L0 / L) (``eq1_rms``, ``eq1_max``, over the lengths where P_r matters).
    """
    lengths = np.asarray(lengths, np.float64)
    p_reverse = np.asarray(p_reverse, np.float64)
    mean = rate.mean(axis=2)
    K = rate.shape[2]
    half = 1.96 * rate.std(axis=2, ddof=1) / math.sqrt(K) if K > 1 else np.full(mean.shape, np.inf)
    matters = (mean.max(axis=1) - mean.min(axis=1)) > 2.0 * np.median(half, axis=1)
    best = p_reverse[np.argmax(mean, axis=1)]
    rng = np.random.default_rng(0)
    boot = np.empty((200, lengths.size))
    for i in range(boot.shape[0]):
        idx = rng.integers(0, K, K)
        boot[i] = p_reverse[np.argmax(rate[:, :, idx].mean(axis=2), axis=1)]
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=0)
    used = np.flatnonzero(matters)
    falls = bool(used.size >= 4 and hi[used[-2:]].max() < lo[used[:2]].min())
    rises = [(float(lengths[a]), float(lengths[c])) for k, a in enumerate(used) for c in used[k + 1:]
             if best[c] > hi[a] + 1e-12]
    i_short = int(np.argmin(np.abs(lengths - SHORT_BL)))
    i_long = int(np.argmin(np.abs(lengths - LONG_BL)))
    short_ok = bool(best[i_short] >= SHORT_MIN_P - 1e-12)
    long_ok = bool(best[i_long] <= LONG_MAX_P + 1e-12)
    ends = short_ok and long_ok
    L, b = lengths[used], best[used]
    slope_short = _slope(L[L <= 5.0], b[L <= 5.0])
    slope_long = _slope(L[L >= 5.0], b[L >= 5.0])
    steep = bool(slope_short < 0 and abs(slope_short) > abs(slope_long))
    dips = [float(lengths[a]) for a in range(lengths.size) if valleys(mean[a], half[a])]
    i_mid = int(np.argmin(np.abs(lengths - MID_BL)))
    mid = bool(MID_P[0] - 1e-12 <= best[i_mid] <= MID_P[1] + 1e-12)
    off_eq1 = best[used] - alpha * np.sqrt(L0 / lengths[used])
    eq1_rms = float(np.sqrt(np.mean(off_eq1 ** 2))) if used.size else float("nan")
    eq1_max = float(np.abs(off_eq1).max()) if used.size else float("nan")
    holds = bool(ends and not rises and falls and not dips)
    shape = bool(ends and not dips and mid and steep)
    at5 = int(np.argmin(np.abs(lengths - 5)))
    skipped = ", ".join(f"{v:g}" for v in lengths[~matters]) or "none"
    at = ", ".join(f"{v:g}" for v in dips)
    peaks = "single-peaked" if not dips else f"a mix worse than both sides at {at} BL"
    value = (f"best P_r {best[i_short]:.2f} at {lengths[i_short]:g} BL, {best[at5]:.2f} at "
             f"{lengths[at5]:g} BL, {best[i_mid]:.2f} at {lengths[i_mid]:g} BL, {best[i_long]:.2f} at "
             f"{lengths[i_long]:g} BL"
             f"{'' if i_long == lengths.size - 1 else f', {best[-1]:.2f} at {lengths[-1]:g} BL'}; "
             f"{_rises_text(lengths, best, rises)}; "
             f"{peaks}; "
             f"slope {slope_short:+.3f}/BL up to 5 BL, {slope_long:+.3f}/BL beyond "
             f"({'steeper' if steep else 'not steeper'} below 5 BL); RMS distance to Eq. 1 {eq1_rms:.2f} "
             f"(lengths where P_r makes no difference: {skipped})")
    return Measured(FINDINGS[7], value, holds, {"lengths": lengths, "best_p_reverse": best,
                                                "best_ci95": np.stack([lo, hi], axis=1),
                                                "p_reverse_matters": matters, "ends_hold": ends,
                                                "short_holds": short_ok, "long_holds": long_ok,
                                                "rises": rises, "falls_beyond_noise": falls,
                                                "steeper_below_5": steep,
                                                "slope_below_5": slope_short, "slope_above_5": slope_long,
                                                "valleys_at": dips, "single_peaked": not dips,
                                                "mid_holds": mid, "shape_holds": shape,
                                                "eq1_rms": eq1_rms, "eq1_max": eq1_max})


def _rises_text(lengths: np.ndarray, best: np.ndarray, rises: list[tuple[float, float]]) -> str:
    """Finding 7's rises for its value: "no rise", or each (up to three) as "best P_r X at a BL ->
    Y at c BL"."""
    if not rises:
        return "no rise"
    at = {float(v): float(b) for v, b in zip(lengths, best, strict=True)}
    shown = ", ".join(f"{at[a]:.1f} at {a:g} BL -> {at[c]:.1f} at {c:g} BL" for a, c in rises[:3])
    more = f" and {len(rises) - 3} more" if len(rises) > 3 else ""
    return f"rises beyond noise: {shown}{more}"


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 2:
        return 0.0
    return float(np.polyfit(x, y, 1)[0])


def protocol_measures(results: dict[str, EvalResult]) -> dict[str, float]:
    """The means behind findings 1-6 for each protocol of ``results``, flat: ``mass_<p>_g``,
    ``outside_<p>``, ``contact_<p>``, ``adaptive_length_bl``, ``gini_reversal`` (whole trial) and
    ``gini_adaptive_last_hour``."""
    out = {f"mass_{p}_g": float(r.mass_g.mean()) for p, r in results.items()}
    out.update({f"outside_{p}": float(r.fraction_outside.mean()) for p, r in results.items()})
    out.update({f"contact_{p}": float(r.fraction_contact.mean()) for p, r in results.items()})
    out.update(adaptive_length_bl=float(results["adaptive"].tunnel_length_bl.mean()),
               gini_reversal=float(results["reversal"].gini_trips.mean()),
               gini_adaptive_last_hour=float(results["adaptive"].gini_trips_per_hour[:, -1].mean()))
    return out


def protocol_findings(results: dict[str, EvalResult]) -> list[Measured]:
    """Findings 1-6 from Active, Reversal and Adaptive evaluated on the same seeds."""
    return [finding_1(results), finding_2(results), finding_3(results), finding_4(results),
            finding_5(results), finding_6(results)]


def as_dicts(measured: list[Measured]) -> list[dict[str, Any]]:
    return [m.to_dict() for m in measured]


__all__ = ["FINDINGS", "Finding", "Measured", "finding_1", "finding_2", "finding_3", "finding_4",
           "finding_5", "finding_6", "finding_7", "finding_8", "protocol_findings", "protocol_measures",
           "as_dicts", "ci", "fmt", "diff_ci", "asdict"]

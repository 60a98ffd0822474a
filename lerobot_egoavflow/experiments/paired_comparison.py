"""Is EgoAVFlow's margin over another method more than the noise of 25 episodes?

Every method is evaluated on the same seeded episodes (the same object start and scene per seed), so
two methods' outcomes pair up by (task, seed). Paired tests use that: McNemar's exact test for the
binary outcomes (only the seeds on which exactly one method succeeded carry information) and the
Wilcoxon signed-rank test for the per-episode mean R_vis. Unpaired success rates get Wilson score
intervals, which stay inside [0, 1] and are not degenerate at 0/25 as the normal interval is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """Wilson score interval of a success rate (None without episodes)."""
    if n == 0:
        return None
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """McNemar's exact test on paired binary outcomes: ``a_only`` pairs where only ``a`` succeeded,
    ``b_only`` the reverse, and the two-sided p-value of ``a_only`` under Binomial(a_only + b_only, 1/2)
    (1.0 when no pair is discordant)."""
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need equal lengths, got {len(a)} and {len(b)}")
    a_arr, b_arr = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    a_only, b_only = int(np.sum(a_arr & ~b_arr)), int(np.sum(~a_arr & b_arr))
    p = stats.binomtest(a_only, a_only + b_only, 0.5).pvalue if a_only + b_only else 1.0
    return {"pairs": len(a_arr), "a_only": a_only, "b_only": b_only, "p_value": float(p)}


def paired_difference(a: Sequence[float], b: Sequence[float]) -> dict:
    """Mean of ``a - b`` over pairs, its standard error, and the two-sided Wilcoxon signed-rank
    p-value (1.0 when every difference is zero; pairs with a zero difference are dropped, as
    Wilcoxon's original test does)."""
    if len(a) != len(b):
        raise ValueError(f"paired values need equal lengths, got {len(a)} and {len(b)}")
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if len(d) == 0:
        return {"pairs": 0, "mean": None, "se": None, "p_value": None}
    se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else 0.0
    p = float(stats.wilcoxon(d).pvalue) if np.any(d != 0) else 1.0
    return {"pairs": len(d), "mean": float(d.mean()), "se": se, "p_value": p}


# The binary outcomes compared, each read off an episode record (None where the record predates it).
OUTCOMES = {
    "success": lambda r: r["success"],
    "success_in_image": lambda r: r.get("success_in_image"),
    "placed": lambda r: r.get("task_achieved"),
    "grasp_failure": lambda r: r["failure"] == "grasp_failure",
}


def compare_methods(records_a: list[dict], records_b: list[dict]) -> dict:
    """Paired comparison of two methods' (or two evaluations') episode records, the benchmark's
    ``.jsonl`` lines, matched by (task, seed): McNemar's test per outcome of :data:`OUTCOMES` (None
    where a record lacks it) and the R_vis difference; episodes only one side has are left out and
    ``pairs`` says how many matched."""
    by_key = {(r["task"], r["seed"]): r for r in records_b}
    pairs = [(r, by_key[(r["task"], r["seed"])]) for r in records_a if (r["task"], r["seed"]) in by_key]
    ra, rb = [p[0] for p in pairs], [p[1] for p in pairs]
    out: dict = {"pairs": len(pairs)}
    for name, outcome in OUTCOMES.items():
        a, b = [outcome(r) for r in ra], [outcome(r) for r in rb]
        out[name] = None if None in a or None in b else mcnemar_exact(a, b)
    out["r_vis"] = paired_difference([r["r_vis_mean"] for r in ra], [r["r_vis_mean"] for r in rb])
    return out

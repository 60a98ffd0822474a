"""The benchmark's statistics: per-method summaries of the episode records, Table I's ratio, totals
over tasks, and whether one method's margin over another is more than the noise of 25 episodes.

Every method is evaluated on the same seeded episodes (the same object start and scene per seed), so
two methods' outcomes pair up by (task, seed). Paired tests use that: McNemar's exact test for the
binary outcomes (only the seeds on which exactly one method succeeded carry information) and the
Wilcoxon signed-rank test for the per-episode mean R_vis. Unpaired success rates get Wilson score
intervals, which stay inside [0, 1] and are not degenerate at 0/25 as the normal interval is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import stats

from lerobot_egoavflow.experiments.benchmark.records import FAILURE_CATEGORIES, EpisodeRecord, read_records


def mean_and_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and its standard error (sample std / sqrt(n); 0 for a single value)."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) == 0:
        return float("nan"), float("nan")
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0
    return float(x.mean()), se


def summarize_method(records: list[EpisodeRecord]) -> dict:
    """Success count, mean R_vis +- SE, failure counts and the replans' diagnostics of one method."""
    r_vis, r_vis_se = mean_and_se([r["r_vis_mean"] for r in records])
    failures = {c: sum(r["failure"] == c for r in records) for c in FAILURE_CATEGORIES}
    replans = [rp for r in records for rp in r["replans"]]
    svdd = [rp for rp in replans if "terms" in rp]

    def mean_of(values):
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    n = len(records)
    successes = sum(r["success"] for r in records)
    # Placed with the object's points inside the image at every step, occlusion ignored (None for
    # records written before this was logged).
    in_image = (
        sum(r["success_in_image"] for r in records)
        if records and all(r.get("success_in_image") is not None for r in records)
        else None
    )
    seen = count_logged(records, "success_object_seen")
    out = {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else None,
        "success_ci95": wilson_interval(successes, n),
        "successes_in_image": in_image,
        "success_in_image_ci95": None if in_image is None else wilson_interval(in_image, n),
        # Placed with at least one object point visible at every step (None: not logged).
        "successes_object_seen": seen,
        "success_object_seen_ci95": None if seen is None else wilson_interval(seen, n),
        "r_vis_mean": r_vis,
        "r_vis_se": r_vis_se,
        "min_visible_fraction_mean": mean_of([r["min_visible_fraction"] for r in records]),
        # The manipulation alone (object placed, visibility aside) and the share of steps that kept
        # the object in view: how far each method got towards a success.
        "task_achieved": sum(bool(r.get("task_achieved", False)) for r in records),
        "steps_in_view_share": mean_of(
            [
                np.mean(np.asarray(r["visible_fraction"]) >= r["in_view_threshold"])
                for r in records
                if r["visible_fraction"] and r.get("in_view_threshold") is not None
            ]
        ),
        "failures": failures,
        "camera_unreachable_share": mean_of([r["camera_unreachable_share"] for r in records]),
        "sight_shares": sight_shares(records),
        "replans": len(replans),
        "realised_r_vis_per_replan": mean_of([rp["realised_r_vis"] for rp in replans]),
        "flow_error_m": mean_of([rp["flow_error_m"] for rp in replans]),
        "seeds": [r["seed"] for r in records],
        # The evaluation's torch thread counts (records written before they were logged: none).
        "torch_threads": sorted({r["torch_threads"] for r in records if r.get("torch_threads") is not None}),
        "wall_s": float(sum(r["wall_s"] for r in records)),
    }
    if svdd:
        out["svdd"] = {
            "predicted_r_vis": mean_of([rp["terms"].get("vis") for rp in svdd]),
            "reward": mean_of([rp["reward"] for rp in svdd]),
            # How different the M candidates were: the largest max - min over the denoising steps.
            "candidate_reward_spread": mean_of(
                [max(np.subtract(rp["candidate_reward_max"], rp["candidate_reward_min"])) for rp in svdd]
            ),
            "replans_with_predicted_full_visibility": float(
                np.mean([rp["terms"].get("vis", 0) >= 0.999 for rp in svdd])
            ),
        }
    return out


def count_logged(records: list[EpisodeRecord], field: str) -> int | None:
    """How many records have ``field`` true; None when any record lacks it (written before it was
    logged), so that "not logged" never counts as 0."""
    if not records or any(r.get(field) is None for r in records):
        return None
    return int(sum(bool(r[field]) for r in records))


def sight_shares(records: list[EpisodeRecord]) -> dict[str, float] | None:
    """Share of the object's point-steps per sight category (visible, outside the image, hidden by
    the WidowX, the Z1, the scene, the object itself), pooled over episodes; None for records written
    before it was logged."""
    if not records or not all(r.get("sight_counts") is not None for r in records):
        return None
    totals = {c: sum(r["sight_counts"].get(c, 0) for r in records) for c in records[0]["sight_counts"]}
    n = sum(totals.values())
    return {c: (k / n if n else 0.0) for c, k in totals.items()}


def success_ratio(successes: dict[str, int], method: str = "egoavflow") -> float | None:
    """``method``'s successes over the best other method's (Table I's ratio); None when undefined."""
    if method not in successes:
        return None
    others = [v for k, v in successes.items() if k != method]
    if not others:
        return None
    best_other = max(others)
    if best_other == 0:
        return None if successes[method] == 0 else float("inf")
    return successes[method] / best_other


def paired_comparisons(records: dict[str, list[EpisodeRecord]], method: str = "egoavflow") -> dict[str, dict]:
    """``method`` against every other method on the same seeded episodes (McNemar's exact test on
    each outcome, Wilcoxon on the per-episode R_vis; :func:`compare_methods`)."""
    if method not in records:
        return {}
    return {m: compare_methods(records[method], r) for m, r in records.items() if m != method}


def variant_against_main(task_dir: Path, records: dict[str, list[EpisodeRecord]]) -> dict[str, dict]:
    """Each method's variant episodes against the same method's episodes in ``task_dir/eval`` (the
    folder's own evaluation, same policy and seeds), where those exist."""
    out = {}
    for m, r in records.items():
        main = read_records(task_dir / "eval" / f"{m}.jsonl")
        if main:
            out[m] = compare_methods(r, main)
    return out


def aggregate(tasks: dict[str, dict], methods: tuple[str, ...]) -> dict:
    """Totals over tasks per method (episodes, successes, failures, R_vis pooled over episodes)."""
    overall = {}
    for m in methods:
        per = [tasks[t]["methods"][m] for t in tasks if m in tasks[t]["methods"]]
        n = sum(p["episodes"] for p in per)
        overall[m] = {
            "episodes": n,
            "successes": sum(p["successes"] for p in per),
            "success_rate": (sum(p["successes"] for p in per) / n) if n else None,
            "successes_in_image": (
                None
                if any(p.get("successes_in_image") is None for p in per)
                else sum(p["successes_in_image"] for p in per)
            ),
            "successes_object_seen": (
                None
                if not per or any(p.get("successes_object_seen") is None for p in per)
                else sum(p["successes_object_seen"] for p in per)
            ),
            "failures": {c: sum(p["failures"][c] for p in per) for c in FAILURE_CATEGORIES},
            "r_vis_mean_of_tasks": float(np.mean([p["r_vis_mean"] for p in per])) if per else None,
        }
    return overall


# ---------------------------------------------------------------------------- intervals and paired tests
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
    mean, se = mean_and_se(d)
    p = float(stats.wilcoxon(d).pvalue) if np.any(d != 0) else 1.0
    return {"pairs": len(d), "mean": mean, "se": se, "p_value": p}


# The binary outcomes compared, each read off an episode record (None where the record predates it).
OUTCOMES = {
    "success": lambda r: r["success"],
    "success_in_image": lambda r: r.get("success_in_image"),
    "success_object_seen": lambda r: r.get("success_object_seen"),
    "placed": lambda r: r.get("task_achieved"),
    "grasp_failure": lambda r: r["failure"] == "grasp_failure",
}


def compare_methods(records_a: list[EpisodeRecord], records_b: list[EpisodeRecord]) -> dict:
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

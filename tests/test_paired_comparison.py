"""Paired comparisons of methods on the same seeds, against closed forms and brute-force enumeration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_egoavflow.experiments.benchmark.statistics import (
    compare_methods,
    mcnemar_exact,
    paired_difference,
    wilson_interval,
)

Z95 = 1.959963984540054


def _wilson_closed_form(k: int, n: int) -> tuple[float, float]:
    p = k / n
    centre = (p + Z95**2 / (2 * n)) / (1 + Z95**2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / (1 + Z95**2 / n)
    return centre - half, centre + half


@pytest.mark.parametrize("k", [0, 1, 5, 17, 25])
def test_wilson_interval_matches_the_closed_form(k):
    lo, hi = wilson_interval(k, 25)
    assert (lo, hi) == pytest.approx(_wilson_closed_form(k, 25), abs=1e-9)
    assert 0.0 <= lo <= k / 25 <= hi <= 1.0


def test_wilson_interval_at_zero_successes_is_not_degenerate():
    lo, hi = wilson_interval(0, 25)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(Z95**2 / (25 + Z95**2))
    assert wilson_interval(0, 0) is None


def _mcnemar_brute_force(a_only: int, b_only: int) -> float:
    """Two-sided exact p: the probability, under a fair coin for each discordant pair, of a split at
    least as unlikely as the observed one."""
    n = a_only + b_only
    probs = [math.comb(n, i) / 2**n for i in range(n + 1)]
    return min(1.0, sum(q for q in probs if q <= probs[a_only] * (1 + 1e-12)))


def test_mcnemar_exact_against_known_values_and_enumeration():
    six_to_none = [True] * 6 + [False] * 19
    assert mcnemar_exact(six_to_none, [False] * 25) == {
        "pairs": 25,
        "a_only": 6,
        "b_only": 0,
        "p_value": 2 / 64,
    }
    # Concordant pairs carry no information: the same p with any number of shared successes.
    assert mcnemar_exact([True] * 4 + [True, False], [True] * 4 + [False, True])["p_value"] == 1.0
    assert mcnemar_exact([True, False], [True, False])["p_value"] == 1.0
    rng = np.random.default_rng(0)
    for _ in range(30):
        a, b = rng.random(25) < rng.random(), rng.random(25) < rng.random()
        c = mcnemar_exact(a, b)
        assert (c["a_only"], c["b_only"]) == (int(np.sum(a & ~b)), int(np.sum(~a & b)))
        if c["a_only"] + c["b_only"]:
            assert c["p_value"] == pytest.approx(_mcnemar_brute_force(c["a_only"], c["b_only"]))
    with pytest.raises(ValueError, match="equal lengths"):
        mcnemar_exact([True], [True, False])


def test_paired_difference_mean_se_and_signed_rank_p():
    d = paired_difference([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    assert (d["pairs"], d["mean"], d["se"]) == (3, pytest.approx(2.0), pytest.approx(1 / math.sqrt(3)))
    # Five positive differences of distinct sizes: the exact two-sided p is 2 / 2**5.
    assert paired_difference([0.5, 0.4, 0.3, 0.2, 0.1], [0.0] * 5)["p_value"] == pytest.approx(2 / 32)
    assert paired_difference([0.3, 0.3], [0.3, 0.3]) == {"pairs": 2, "mean": 0.0, "se": 0.0, "p_value": 1.0}
    assert paired_difference([], [])["mean"] is None


def _rec(task, seed, success, r_vis, in_image=None, failure=None, seen=None):
    return {
        "task": task,
        "seed": seed,
        "success": success,
        "success_in_image": success if in_image is None else in_image,
        "success_object_seen": success if seen is None else seen,
        "task_achieved": success,
        "failure": failure or ("none" if success else "out_of_view"),
        "r_vis_mean": r_vis,
    }


def test_compare_methods_pairs_by_task_and_seed():
    a = [
        _rec("spray", 0, True, 0.5),
        _rec("spray", 1, False, 0.4, in_image=True, seen=True),
        _rec("towel", 0, False, 0.3, failure="grasp_failure"),
    ]
    # Another order, another task's seed 0, and a seed the first method lacks.
    b = [
        _rec("towel", 0, True, 0.1),
        _rec("spray", 2, True, 0.9),
        _rec("spray", 1, False, 0.2),
        _rec("spray", 0, False, 0.5, seen=True),
    ]
    c = compare_methods(a, b)
    assert c["pairs"] == 3
    assert (c["success"]["a_only"], c["success"]["b_only"]) == (1, 1)  # spray 0 / towel 0
    assert (c["success_in_image"]["a_only"], c["success_in_image"]["b_only"]) == (2, 1)
    assert (c["placed"]["a_only"], c["placed"]["b_only"]) == (1, 1)
    # one point seen: spray 1 only a's; spray 0 both; towel 0 only b's
    assert (c["success_object_seen"]["a_only"], c["success_object_seen"]["b_only"]) == (1, 1)
    assert (c["grasp_failure"]["a_only"], c["grasp_failure"]["b_only"]) == (1, 0)  # towel 0
    assert c["r_vis"]["mean"] == pytest.approx(((0.5 - 0.5) + (0.4 - 0.2) + (0.3 - 0.1)) / 3)
    later = ("success_in_image", "task_achieved", "success_object_seen")
    older = [{k: v for k, v in r.items() if k not in later} for r in a]
    c_older = compare_methods(older, b)
    assert c_older["success_in_image"] is None and c_older["placed"] is None
    assert c_older["success_object_seen"] is None
    assert c_older["success"] == c["success"]

"""egoavflow-benchmark: the coverage metrics against brute force, the statistics against known answers,
and ``--quick`` end to end (every output file, well formed, consistent with the raw records), resumed."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import matplotlib.image
import numpy as np
import pytest

from lerobot_egoavflow.experiments import benchmark
from lerobot_egoavflow.experiments.benchmark import reports, stages
from lerobot_egoavflow.experiments.benchmark.config import BASELINE_METHODS, METHODS
from lerobot_egoavflow.experiments.benchmark.records import (
    FAILURE_CATEGORIES,
    RECORD_V1_LATER_FIELDS,
    RECORD_V2_LATER_FIELDS,
    RESULTS_SCHEMA_VERSION,
    SCHEMA_VERSION,
    EpisodeRecord,
    json_default,
    read_records,
    write_records,
)
from lerobot_egoavflow.experiments.benchmark.rollout import object_seen_success
from lerobot_egoavflow.experiments.benchmark.statistics import (
    compare_methods,
    mean_and_se,
    success_ratio,
    summarize_method,
)
from lerobot_egoavflow.experiments.coverage import (
    CoverageConfig,
    CoverageResult,
    best_view_curves,
    coverage,
    fixed_views_visibility,
    ring_views,
    views_by_coverage,
    visible_share,
)
from lerobot_egoavflow.features import ACTION, FLOW, IMAGE, STATE

TASK = "spray"
# The --quick run's episode records as the benchmark wrote them before records carried a schema version.
V1_RECORDS = Path(__file__).parent / "data" / "benchmark_quick_v1"
# The --quick run's episode records with the current code, one evaluation thread (the known answer a
# refactor must reproduce; rewritten, with `egoavflow-benchmark --quick --out DIR` and DIR/spray/eval/*,
# only when a change of behaviour is intended).
QUICK_RECORDS = Path(__file__).parent / "data" / "benchmark_quick"


pytestmark = pytest.mark.usefixtures("single_thread")


# ---------------------------------------------------------------------------------------------- coverage
def _brute_force_coverage(visible_vtn: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    V, T, N = visible_vtn.shape
    k = np.zeros((V, T))
    c = np.zeros(V)
    for v in range(V):
        hits = 0
        for t in range(T):
            seen = 0
            for n in range(N):
                seen += bool(visible_vtn[v, t, n])
            k[v, t] = seen / N
            hits += 10 * seen >= round(10 * threshold * N)  # integer test: no rounding issues
        c[v] = hits / T
    return k, c


def test_coverage_matches_brute_force_on_random_visibility():
    rng = np.random.default_rng(0)
    for _ in range(20):
        V, T, N = rng.integers(1, 7), rng.integers(1, 30), rng.integers(1, 11)
        vis = rng.random((V, T, N)) < rng.random()
        k_ref, c_ref = _brute_force_coverage(vis, 0.7)
        np.testing.assert_allclose(visible_share(vis), k_ref)
        np.testing.assert_allclose(coverage(visible_share(vis), 0.7), c_ref)


def test_coverage_threshold_is_inclusive_and_views_sort_by_coverage():
    # 7 of 10 points is exactly the paper's 0.7 (7 / 10 is 0.7000000000000001 or 0.69999... in floats)
    vis = np.zeros((3, 4, 10), dtype=bool)
    vis[0, :, :7] = True  # always 0.7: C = 1
    vis[1, :2, :] = True  # full, then nothing: C = 0.5
    vis[2, :, :6] = True  # always 0.6: C = 0
    c = coverage(visible_share(vis))
    np.testing.assert_allclose(c, [1.0, 0.5, 0.0])
    assert views_by_coverage(c).tolist() == [0, 1, 2]
    best, k_best, k_step_best, step_best_view = best_view_curves(visible_share(vis), c)
    assert best == 0
    np.testing.assert_allclose(k_best, 0.7)
    np.testing.assert_allclose(k_step_best, [1.0, 1.0, 0.7, 0.7])
    assert step_best_view.tolist() == [1, 1, 0, 0]
    with pytest.raises(ValueError, match="views, steps, points"):
        visible_share(np.zeros((3, 4)))


def test_ring_views_look_at_the_task_centre():
    cfg = CoverageConfig(views="ring", n_azimuth=5, heights=(0.1, 0.4))
    centre = np.array([0.1, -0.2, 0.0])
    views = ring_views(centre, cfg)
    assert views.shape == (10, 4, 4)
    target = np.array([0.1, -0.2, cfg.look_at_height])
    for T in views:
        to_target = target - T[:3, 3]
        np.testing.assert_allclose(T[:3, 2], to_target / np.linalg.norm(to_target), atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(T[:2, 3] - centre[:2]), cfg.radius)
        assert T[2, 1] < 0  # image down points down
    with pytest.raises(ValueError, match="views must be"):
        CoverageConfig(views="tripod")


# ---------------------------------------------------------------------------------------------- statistics
def test_success_ratio_in_the_papers_style():
    assert success_ratio({"egoavflow": 20, "hvi": 10, "fixed": 5}) == pytest.approx(2.0)
    assert success_ratio({"egoavflow": 18, "hvi": 10, "fixed": 11}) == pytest.approx(18 / 11)
    assert success_ratio({"egoavflow": 3, "hvi": 0, "fixed": 0}) == math.inf
    assert success_ratio({"egoavflow": 0, "hvi": 0}) is None
    assert success_ratio({"hvi": 4}) is None
    assert reports._fmt_ratio(2.0) == "×2.0" and reports._fmt_ratio(None) == "n/a"


def test_mean_and_standard_error():
    mean, se = mean_and_se([0.2, 0.4, 0.6, 0.8])
    assert mean == pytest.approx(0.5)
    assert se == pytest.approx(np.std([0.2, 0.4, 0.6, 0.8], ddof=1) / 2.0)
    assert mean_and_se([0.3]) == (0.3, 0.0)


def _record(seed, success, failure, r_vis, replans=(), visible=(0.5,), in_image=None):
    return {
        "seed": seed,
        "success": success,
        "success_in_image": success if in_image is None else in_image,
        "task_achieved": success or failure == "out_of_view",
        "failure": failure,
        "r_vis_mean": r_vis,
        "min_visible_fraction": min(visible),
        "visible_fraction": list(visible),
        "in_view_threshold": 0.7,
        "camera_unreachable_share": 0.0,
        "wall_s": 2.0,
        "replans": list(replans),
        "torch_threads": 1,
    }


def test_summarize_method_counts_and_averages():
    svdd_plan = {
        "terms": {"vis": 1.0},
        "reward": 1.2,
        "candidate_reward_max": [0.5, 1.2],
        "candidate_reward_min": [0.1, 1.2],
        "realised_r_vis": 0.8,
        "flow_error_m": 0.02,
    }
    records = [
        _record(0, True, "none", 0.9, [svdd_plan], visible=(0.75, 1.0)),
        _record(1, False, "out_of_view", 0.5, [svdd_plan], visible=(1.0, 0.5, 0.7, 0.0), in_image=True),
        _record(2, False, "grasp_failure", 0.4),
    ]
    s = summarize_method(records)
    assert (s["episodes"], s["successes"], s["successes_in_image"]) == (3, 1, 2)
    older = [{k: v for k, v in r.items() if k != "success_in_image"} for r in records]
    assert summarize_method(older)["successes_in_image"] is None  # not logged: not counted as 0
    assert s["failures"] == {"grasp_failure": 1, "out_of_view": 1, "object_pose_failure": 0}
    assert s["r_vis_mean"] == pytest.approx(0.6)
    assert s["svdd"]["candidate_reward_spread"] == pytest.approx(0.4)
    assert s["svdd"]["predicted_r_vis"] == pytest.approx(1.0)
    assert s["replans"] == 2 and s["realised_r_vis_per_replan"] == pytest.approx(0.8)
    assert s["wall_s"] == pytest.approx(6.0)
    assert s["torch_threads"] == [1]
    assert summarize_method([*records, {**records[0], "torch_threads": 2}])["torch_threads"] == [1, 2]
    older = [{k: v for k, v in r.items() if k != "torch_threads"} for r in records]
    assert summarize_method(older)["torch_threads"] == []
    assert s["task_achieved"] == 2
    # steps with at least 70 % of the object in view (inclusive): 2/2, 2/4, 0/1
    assert s["steps_in_view_share"] == pytest.approx((1.0 + 0.5 + 0.0) / 3)


def test_one_point_criterion_on_hand_built_sight_sequences():
    """Placed, and at every step at least one of the object's points visible; no share required."""
    assert object_seen_success(True, [4, 1, 1, 2, 4])  # one point of four suffices at every step
    assert not object_seen_success(True, [4, 1, 0, 3, 4])  # one step without any: not seen throughout
    assert not object_seen_success(False, [4, 4, 4])  # visible throughout but not placed
    assert object_seen_success(True, [])  # nothing to violate (an episode placed at once)
    # The three criteria on one episode whose object shows 1 of 4 points at one step (25 %): strict
    # (70 %) and in-image differ from the one-point criterion exactly there.
    a = {**_record(0, False, "out_of_view", 0.5, visible=(1.0, 0.25, 1.0)), "success_object_seen": True}
    b = {**_record(0, False, "out_of_view", 0.4, visible=(1.0, 0.0, 1.0)), "success_object_seen": False}
    assert summarize_method([a])["successes_object_seen"] == 1
    assert summarize_method([a])["success_object_seen_ci95"] == pytest.approx((0.2065, 1.0), abs=1e-4)
    c = compare_methods([{**a, "task": TASK}], [{**b, "task": TASK}])
    assert (c["success_object_seen"]["a_only"], c["success_object_seen"]["b_only"]) == (1, 0)
    assert (c["success"]["a_only"], c["success"]["b_only"]) == (0, 0)


def test_threads_line_says_which_evaluations_did_not_log_their_threads():
    def results(*counts):
        methods = {f"m{i}": {"torch_threads": c} for i, c in enumerate(counts)}
        return {"tasks": {"spray": {"methods": methods}}}

    line = reports._threads_line
    assert line(results([1], [1, 2])) == "Evaluation torch threads: 1, 2.\n\n"
    assert "1 (1 task-method evaluations written before" in line(results([1], []))
    assert "not logged" in line(results([], []))


def test_folders_made_before_pi_vs_output_was_a_setting_resume_as_x0(tmp_path):
    """A saved ``view_prediction_type`` of None (or none at all) meant the policy's x0 then."""
    from lerobot_egoavflow.experiments.benchmark.config import BenchmarkConfig, check_config

    saved = BenchmarkConfig(tasks=(TASK,)).to_dict()
    for legacy in (
        {**saved, "view_prediction_type": None},
        {k: v for k, v in saved.items() if k != "view_prediction_type"},
    ):
        out = tmp_path / str(len(legacy))
        out.mkdir()
        (out / "config.json").write_text(json.dumps(legacy))
        with pytest.raises(ValueError, match="view_prediction_type: saved 'sample', now 'epsilon'"):
            check_config(out, BenchmarkConfig(tasks=(TASK,)))
        check_config(out, BenchmarkConfig(tasks=(TASK,), view_prediction_type="sample"))
        assert json.loads((out / "config.json").read_text())["view_prediction_type"] == "sample"
    with pytest.raises(ValueError, match="--view-prediction-type must be"):
        BenchmarkConfig(view_prediction_type="v_prediction")


def test_compiled_training_reaches_the_policy_and_resumes_an_eager_folder(tmp_path):
    """``--compile-training`` becomes the policy's ``compile_training``; it changes no learned result,
    so a folder trained eagerly resumes with it, while a setting that does change it is refused."""
    import draccus
    from lerobot_egoavflow.policies.egoavflow import EgoAVFlowConfig

    from lerobot_egoavflow.experiments.benchmark.config import BenchmarkConfig, check_config
    from lerobot_egoavflow.experiments.benchmark.stages import egoavflow_train_command

    def policy_config(config: BenchmarkConfig) -> EgoAVFlowConfig:
        cmd = egoavflow_train_command(TASK, tmp_path / "ds", tmp_path / "train", config, 100, 100)
        args = [a.replace("--policy.", "--") for a in cmd if a.startswith("--policy.")]
        return draccus.parse(EgoAVFlowConfig, args=[a for a in args if not a.startswith("--type=")])

    eager = BenchmarkConfig(tasks=(TASK,), preset="small", hidden_dim=128, num_heads=8, device="cpu")
    compiled = BenchmarkConfig(**{**eager.__dict__, "compile_training": True})
    assert policy_config(compiled).compile_training and not policy_config(eager).compile_training
    assert policy_config(compiled).hidden_dim == 128 and policy_config(compiled).num_heads == 8

    out = tmp_path / "results"
    check_config(out, eager)
    check_config(out, compiled)
    with pytest.raises(ValueError, match="hidden_dim: saved 128, now 64"):
        check_config(out, BenchmarkConfig(**{**eager.__dict__, "hidden_dim": 64}))


# ---------------------------------------------------------------------------------------------- records
def test_records_without_a_version_read_as_the_current_format(tmp_path):
    raw = [json.loads(line) for line in (V1_RECORDS / "egoavflow.jsonl").read_text().splitlines()]
    assert raw and all("schema_version" not in r for r in raw)
    records = read_records(V1_RECORDS / "egoavflow.jsonl")
    assert [r["schema_version"] for r in records] == [SCHEMA_VERSION] * len(raw)
    later = ("schema_version", *RECORD_V2_LATER_FIELDS)
    assert [{k: v for k, v in r.items() if k not in later} for r in records] == raw  # nothing lost
    assert all(r["success_object_seen"] is None for r in records)  # not logged then
    assert set(records[0]) == set(EpisodeRecord.__annotations__)
    # The oldest records lack the fields logged later: they read as "not logged".
    path = tmp_path / "egoavflow.jsonl"
    path.write_text(json.dumps({k: v for k, v in raw[0].items() if k not in RECORD_V1_LATER_FIELDS}) + "\n")
    (oldest,) = read_records(path)
    assert {k: oldest[k] for k in RECORD_V1_LATER_FIELDS} == RECORD_V1_LATER_FIELDS
    assert oldest["oracle_tracking"] is False and oldest["success_in_image"] is None
    s = summarize_method([oldest])
    assert s["successes_in_image"] is None and s["sight_shares"] is None and s["torch_threads"] == []
    assert s["steps_in_view_share"] is None and s["task_achieved"] == 0
    # Written back, an upgraded record is a current one.
    write_records(path, [oldest])
    assert json.loads(path.read_text())["schema_version"] == SCHEMA_VERSION
    assert read_records(path) == [oldest]


def test_version_2_records_read_with_the_one_point_criterion_not_available(tmp_path):
    (current,) = [r for r in read_records(QUICK_RECORDS / "egoavflow.jsonl") if r["seed"] == 0]
    assert current["schema_version"] == SCHEMA_VERSION == 3
    assert isinstance(current["success_object_seen"], bool)
    v2 = {k: v for k, v in current.items() if k not in RECORD_V2_LATER_FIELDS} | {"schema_version": 2}
    path = tmp_path / "egoavflow.jsonl"
    path.write_text(json.dumps(v2) + "\n")
    (upgraded,) = read_records(path)
    assert upgraded == {**current, "success_object_seen": None}
    s = summarize_method([upgraded])
    assert s["successes_object_seen"] is None and s["success_object_seen_ci95"] is None
    assert summarize_method([current, upgraded])["successes_object_seen"] is None  # never counted as 0
    pairs = compare_methods([upgraded], [current])
    assert pairs["success_object_seen"] is None and pairs["success"]["pairs"] == 1
    table = reports._success_rows(
        {
            "config": {"methods": ["egoavflow", "hvi"]},
            "tasks": {"spray": {"methods": {"egoavflow": s, "hvi": summarize_method([current])}}},
        },
        "successes_object_seen",
        "ratio_to_second_best_object_seen",
    )
    assert table[0].startswith("| HVI | 0/1") and table[1] == "| EgoAVFlow | n/a |\n"
    assert table[2] == "| ratio to second best | (n/a) |\n"


def test_records_of_a_newer_version_or_lacking_a_field_are_refused(tmp_path):
    raw = json.loads((V1_RECORDS / "hvi.jsonl").read_text().splitlines()[0])
    path = tmp_path / "hvi.jsonl"
    path.write_text(json.dumps({**raw, "schema_version": SCHEMA_VERSION + 1}) + "\n")
    with pytest.raises(ValueError, match=rf"hvi\.jsonl:1: schema_version {SCHEMA_VERSION + 1} .*newer"):
        read_records(path)
    lacking = {k: v for k, v in raw.items() if k != "r_vis_mean"}
    path.write_text(json.dumps(raw) + "\n" + json.dumps(lacking) + "\n")
    with pytest.raises(
        ValueError, match=r"hvi\.jsonl:2: episode record \(schema version 1\) lacks r_vis_mean"
    ):
        read_records(path)


def _assert_close(actual, expected, where="record"):
    """Equal, floats to 1e-6 relative (the same episode, whatever the summation order of a BLAS)."""
    if isinstance(expected, dict):
        assert set(actual) == set(expected), f"{where}: keys {set(actual) ^ set(expected)}"
        for k in expected:
            _assert_close(actual[k], expected[k], f"{where}.{k}")
    elif isinstance(expected, list):
        assert len(actual) == len(expected), f"{where}: length {len(actual)} != {len(expected)}"
        for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
            _assert_close(a, e, f"{where}[{i}]")
    elif isinstance(expected, float):
        assert actual == pytest.approx(expected, rel=1e-6, abs=1e-9), where
    else:
        assert actual == expected, where


# ---------------------------------------------------------------------------------------------- --quick
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "results"
    assert benchmark.main(["--quick", "--baselines", "--out", str(out)]) == 0
    return out


def _png_ok(path):
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100, path
    assert image[..., :3].std() > 0.02, f"{path} is blank"


@pytest.mark.slow
def test_quick_benchmark_writes_every_output(quick_run):
    out = quick_run
    results = json.loads((out / "results.json").read_text())
    assert results["schema_version"] == RESULTS_SCHEMA_VERSION
    assert results["config"]["quick"] is True and results["config"]["tasks"] == [TASK]
    assert results["command"].startswith("egoavflow-benchmark --quick")
    for name in ("results.md", "r_vis.png", "failures.png", f"{TASK}/coverage.png", f"{TASK}/coverage.npz"):
        assert (out / name).is_file(), name
    for name in ("r_vis.png", "failures.png", f"{TASK}/coverage.png"):
        _png_ok(out / name)

    task = results["tasks"][TASK]
    assert set(task["methods"]) == set(METHODS)
    n = results["config"]["n_episodes"]
    for m, s in task["methods"].items():
        path = out / TASK / "eval" / f"{m}.jsonl"
        assert all(
            json.loads(line)["schema_version"] == SCHEMA_VERSION for line in path.read_text().splitlines()
        )
        records = benchmark.read_records(path)
        assert [r["seed"] for r in records] == list(range(n))
        if benchmark.evaluation_threads(None) == 1:  # the stored run's; another count changes the plans
            # The same episodes as the stored records of the --quick run, wall time aside.
            expected = read_records(QUICK_RECORDS / f"{m}.jsonl")
            _assert_close(
                [{**r, "wall_s": None} for r in records], [{**r, "wall_s": None} for r in expected], m
            )
        assert s["episodes"] == n and 0 <= s["successes"] <= n
        assert s["successes"] + sum(s["failures"].values()) == n
        assert 0.0 <= s["r_vis_mean"] <= 1.0 and s["r_vis_se"] >= 0.0
        assert s["r_vis_mean"] == pytest.approx(np.mean([r["r_vis_mean"] for r in records]))
        for r in records:
            assert r["failure"] in (*FAILURE_CATEGORIES, "none")
            assert r["success"] == (r["failure"] == "none")
            assert isinstance(r["success_in_image"], bool) and (r["success_in_image"] or not r["success"])
            assert isinstance(r["task_achieved"], bool) and (r["task_achieved"] or not r["success"])
            assert 1 <= r["steps"] <= results["config"]["episode_length"]
            assert len(r["visible_fraction"]) == r["steps"]
            assert r["min_visible_fraction"] == pytest.approx(min(r["visible_fraction"]), abs=1e-3)
            assert r["replans"] and r["replans"][0]["t"] == 0
            assert r["torch_threads"] == benchmark.evaluation_threads(None)  # what --quick ran with
            assert sum(rp["executed_steps"] for rp in r["replans"]) == r["steps"]
            if m == "egoavflow":
                rp = r["replans"][0]
                assert set(rp["terms"]) == {"vis", "close", "margin", "safe"}
                assert len(rp["final_candidate_rewards"]) == 10 and len(rp["candidate_reward_max"]) == 10
            if m == "fixed":
                assert r["fixed_view"] == task["best_fixed_view"]["view"]
            if m in BASELINE_METHODS:  # the camera follows EgoAVFlow's view planning
                assert all(rp["view_sampling"] == "svdd" and "terms" in rp for rp in r["replans"])
            # One visible point at every step is the weakest of the three criteria that count occlusion.
            assert isinstance(r["success_object_seen"], bool) and (
                r["success_object_seen"] or not r["success"]
            )
            assert r["success_object_seen"] == (
                r["task_achieved"] and all(v > 0 for v in r["visible_fraction"])
            )
            # The object's points are counted once per step, visible as often as the env said.
            total = sum(r["sight_counts"].values())
            assert total % r["steps"] == 0 and total > 0
            assert r["sight_counts"]["visible"] / total == pytest.approx(
                np.mean(r["visible_fraction"]), abs=1e-3
            )
            assert r["n_action_steps"] == 12 and r["oracle_tracking"] is False
        assert sum(s["sight_shares"].values()) == pytest.approx(1.0)
        assert s["successes_in_image"] == sum(r["success_in_image"] for r in records)
        assert s["successes_object_seen"] == sum(r["success_object_seen"] for r in records)
    successes = {m: s["successes"] for m, s in task["methods"].items()}
    assert task["ratio_to_second_best"] == success_ratio(successes)
    in_image = {m: s["successes_in_image"] for m, s in task["methods"].items()}
    assert task["ratio_to_second_best_in_image"] == success_ratio(in_image)
    seen = {m: s["successes_object_seen"] for m, s in task["methods"].items()}
    assert task["ratio_to_second_best_object_seen"] == success_ratio(seen)
    # The baselines: LeRobot's diffusion policy, trained by lerobot-train with EgoAVFlow's history and H.
    assert set(task["baselines"]) == set(BASELINE_METHODS)
    n_points = json.loads((out / TASK / "dataset" / "meta" / "info.json").read_text())["features"][FLOW][
        "shape"
    ][0]
    for m, inputs in (("image_diffusion", {STATE: [10], IMAGE: [3, 240, 320]}), ("points_diffusion", None)):
        cfg = json.loads((Path(task["baselines"][m]) / "config.json").read_text())
        assert cfg["type"] == "diffusion" and cfg["output_features"]["action"]["shape"] == [10]
        assert (cfg["n_obs_steps"], cfg["horizon"], cfg["n_action_steps"]) == (3, 16, 12)
        shapes = {k: v["shape"] for k, v in cfg["input_features"].items()}
        assert shapes == (inputs or {STATE: [10], "observation.environment_state": [4 * n_points]}), m
        assert cfg["pretrained_backbone_weights"] is None  # nothing downloaded
    # The paired comparison counts the seeds straight from the records.
    mine = {r["seed"]: r for r in benchmark.read_records(out / TASK / "eval" / "egoavflow.jsonl")}
    assert set(task["paired"]) == set(METHODS) - {"egoavflow"}
    for m, c in task["paired"].items():
        other = benchmark.read_records(out / TASK / "eval" / f"{m}.jsonl")
        assert c["pairs"] == n
        for key, field in (
            ("success", "success"),
            ("success_in_image", "success_in_image"),
            ("success_object_seen", "success_object_seen"),
            ("placed", "task_achieved"),
        ):
            assert c[key]["a_only"] == sum(mine[r["seed"]][field] and not r[field] for r in other)
            assert c[key]["b_only"] == sum(r[field] and not mine[r["seed"]][field] for r in other)
        diff = np.mean([mine[r["seed"]]["r_vis_mean"] - r["r_vis_mean"] for r in other])
        assert c["r_vis"]["mean"] == pytest.approx(diff)
    assert results["paired_overall"] == task["paired"]  # one task: pooling changes nothing
    assert task["paired_with_main"] is None  # the folder's own evaluation is no variant
    for s in task["methods"].values():
        lo, hi = s["success_ci95"]
        assert lo <= s["success_rate"] <= hi

    md = (out / "results.md").read_text()
    assert "EgoAVFlow against each method on the same seeds" in md and "95 % Wilson intervals" in md
    assert results["command"] in md
    assert "| Method | Spray |" in md
    for m in METHODS:
        s = task["methods"][m]
        assert f"{s['successes']}/{s['episodes']}" in md
        assert f"{s['r_vis_mean']:.3f} ± {s['r_vis_se']:.3f}" in md
    assert "ratio to second best" in md and "Grasping failure" in md and "Out-of-viewpoint" in md
    fit = task["fit"]
    assert fit["samples"] >= 1 and fit["chunk_error_m"] >= 0 and fit["mean_position_baseline_m"] > 0
    assert "Object placed, visibility aside" in md
    assert "Where the object's query points were" in md and "behind the WidowX" in md
    assert f"Evaluation torch threads: {benchmark.evaluation_threads(None)}." in md
    assert "Success with the object inside the image" in md
    assert "Success with at least one object point visible at every step" in md
    assert "| Diffusion on images |" in md and "| Diffusion on 3D points |" in md
    assert len(task["start_pose"]["gripper_pose"]) == 10  # the demonstrations' typical start
    assert "pi_r and f on their own training demonstrations" in md and f"{fit['chunk_error_m']:.3f}" in md
    assert f"{fit['flow_error_m']:.3f} | {fit['flow_hold_baseline_m']:.3f} |" in md


class _ReplayPolicy:
    """A stand-in for the trained policy: its plan (pi_r's chunk and f's future flow) is the
    demonstration itself, or the current pose and query points held, so
    :func:`benchmark.training_fit` has known answers."""

    def __init__(self, hold: bool):
        self.hold = hold
        self.config = SimpleNamespace(n_obs_steps=3, horizon=24, view_sampling="svdd")
        self.last_plan = None

    def reset(self):
        pass

    def predict_action_chunk(self, batch, generator):
        h = self.config.n_obs_steps
        action, future_flow = batch[ACTION][0], batch[FLOW][0, h:]
        if self.hold:
            action = batch[STATE][0, h - 1].expand(len(action), -1)
            future_flow = batch[FLOW][0, h - 1].expand(len(future_flow), -1, -1)
        self.last_plan = SimpleNamespace(actions=action[None], future_flow=future_flow[None])


@pytest.mark.parametrize("hold", [False, True])
@pytest.mark.slow
def test_training_fit_has_known_answers(quick_run, hold):
    import lerobot_egoavflow.policies.egoavflow as egoavflow_policies

    cfg = egoavflow_policies.EgoAVFlowConfig(preset="small")
    runner = SimpleNamespace(policy=_ReplayPolicy(hold), preprocessor=lambda batch: batch)
    runner.policy.config.observation_delta_indices = cfg.observation_delta_indices
    runner.policy.config.action_delta_indices = cfg.action_delta_indices
    runner.policy.config.reward_delta_indices = None
    dataset = quick_run / TASK / "dataset"
    fit = benchmark.training_fit(runner, dataset, f"egoavflow/sim_{TASK}", max_samples=20)
    assert runner.policy.config.view_sampling == "svdd"  # restored
    if hold:
        assert fit["chunk_error_m"] == pytest.approx(fit["hold_pose_baseline_m"], rel=1e-9)
        assert fit["chunk_error_m"] > 0
        assert fit["flow_error_m"] == pytest.approx(fit["flow_hold_baseline_m"], rel=1e-9)
        assert fit["flow_error_m"] > 0
    else:
        assert fit["chunk_error_m"] == 0 and fit["first_step_error_m"] == 0
        assert fit["grasp_within_2cm"] in (None, 1.0)
        assert fit["flow_error_m"] == 0 and fit["flow_hold_baseline_m"] > 0
    assert fit["mean_position_baseline_m"] > 0 and fit["samples"] >= 1


@pytest.mark.slow
def test_quick_coverage_is_consistent_with_the_raw_visibility(quick_run):
    results = json.loads((quick_run / "results.json").read_text())
    summary = results["tasks"][TASK]["coverage"]
    raw = CoverageResult.load(quick_run / TASK / "coverage.npz")
    counted = (
        raw.visible_vtn[..., : raw.n_object_points] if summary["points"] == "object" else raw.visible_vtn
    )
    k_ref, c_ref = _brute_force_coverage(counted, summary["threshold"])
    c = np.asarray(summary["coverage"])
    assert c.shape == (summary["n_views"],) and np.all((c >= 0) & (c <= 1))
    np.testing.assert_allclose(c, c_ref)
    assert summary["n_steps"] == k_ref.shape[1] and summary["n_points"] == counted.shape[2]
    assert summary["best_fixed_view_coverage"] == pytest.approx(c_ref.max())
    assert summary["per_step_best_coverage"] == pytest.approx(
        np.mean(k_ref.max(axis=0) >= summary["threshold"])
    )
    assert summary["views_full_throughout"] == int(np.all(k_ref >= 1.0, axis=1).sum())


def test_fixed_view_visibility_is_the_envs_own_for_its_camera():
    """From the env's current camera pose, the fixed-view test sees what the env's indicator sees."""
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    env = EgoAVFlowEnv(TASK, pixels=False)
    for seed in range(3):
        env.reset(seed=seed)
        points = env.task_spec.points_world(env.object_pose_world())
        ours = fixed_views_visibility(env, env.T_world_cam()[None], points)[0]
        assert ours.tolist() == env.visibility(points, env.T_world_cam()).tolist()


@pytest.mark.slow
def test_quick_benchmark_resumes_and_refuses_other_settings(quick_run):
    out = quick_run
    eval_dir = out / TASK / "eval"
    kept = (eval_dir / "egoavflow.jsonl").read_bytes()
    hvi = eval_dir / "hvi.jsonl"
    original = benchmark.read_records(hvi)
    hvi.write_text('{"task": "spray", "method": "hvi", "se')  # a line torn by a crash
    # Records written before records carried a version are kept and read as the current format.
    fixed = eval_dir / "fixed.jsonl"
    current = fixed.read_text().splitlines()
    unversioned = [{k: v for k, v in json.loads(line).items() if k != "schema_version"} for line in current]
    fixed.write_text("".join(json.dumps(r) + "\n" for r in unversioned))
    state = json.loads((out / TASK / "state.json").read_text())
    assert {"demos", "dataset", "train", "coverage", "fixed_view"} <= set(state)

    assert benchmark.main(["--quick", "--out", str(out)]) == 0
    assert (eval_dir / "egoavflow.jsonl").read_bytes() == kept  # finished episodes are not redone
    redone = benchmark.read_records(hvi)
    assert [r["seed"] for r in redone] == [r["seed"] for r in original]
    assert redone[0]["r_vis_mean"] == pytest.approx(original[0]["r_vis_mean"])  # seeded: the same episode
    assert json.loads((out / TASK / "state.json").read_text()) == state
    assert (
        fixed.read_text().splitlines() == current
    )  # not redone (wall times too), rewritten as the current version

    with pytest.raises(ValueError, match=r"config\.json.*train_steps"):
        benchmark.main(["--quick", "--out", str(out), "--steps", "3"])


def test_evaluation_threads_default_to_the_stages_setting(monkeypatch):
    from lerobot_egoavflow.experiments.benchmark.rollout import evaluation_threads

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert evaluation_threads(None) == 1 and evaluation_threads(2) == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert evaluation_threads(None) == 3
    monkeypatch.setenv("OMP_NUM_THREADS", "two")
    with pytest.raises(ValueError, match="OMP_NUM_THREADS='two'"):
        evaluation_threads(None)
    with pytest.raises(ValueError, match="--threads must be >= 1"):
        evaluation_threads(0)


@pytest.mark.slow
def test_oracle_tracking_feeds_the_policy_the_true_points_and_h_sets_the_replanning(quick_run):
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    env = EgoAVFlowEnv(TASK, pixels=False, episode_length=5)
    model = stages.trained_policy_dir(quick_run / TASK / "train")
    runner = benchmark.PolicyRunner(model, env, n_action_steps=2, oracle_tracking=True)
    fed, truth = [], []
    env_preprocessor = runner.env_preprocessor

    def spy(batch):
        fed.append(np.asarray(batch[FLOW][0]))
        truth.append(env.perfect_flow_observation())
        return env_preprocessor(batch)

    runner.env_preprocessor = spy
    record = runner.run_episode(0, "hvi")
    assert len(fed) == record["steps"] == 5
    for observed, true in zip(fed, truth, strict=True):
        np.testing.assert_allclose(observed, true, atol=1e-6)
    assert [rp["executed_steps"] for rp in record["replans"]] == [2, 2, 1]
    assert record["n_action_steps"] == 2 and record["oracle_tracking"] is True
    with pytest.raises(ValueError, match=r"n_action_steps must be in \[1, 24\] .*\(horizon 24\), got 25"):
        benchmark.PolicyRunner(model, env, n_action_steps=25)


@pytest.mark.slow
def test_evaluation_variant_writes_its_own_records_and_tables(quick_run):
    out = quick_run
    config_json = (out / "config.json").read_bytes()
    main_records = {m: (out / TASK / "eval" / f"{m}.jsonl").read_bytes() for m in METHODS}
    argv = ["--quick", "--out", str(out), "--methods", "hvi", "--n-action-steps", "4", "--oracle-tracking"]
    assert benchmark.main(argv) == 0
    records = benchmark.read_records(out / TASK / "eval_H4_oracle" / "hvi.jsonl")
    n = json.loads(config_json)["n_episodes"]
    assert [r["seed"] for r in records] == list(range(n))
    for r in records:
        assert r["n_action_steps"] == 4 and r["oracle_tracking"] is True
        executed = [rp["executed_steps"] for rp in r["replans"]]
        assert all(e == 4 for e in executed[:-1]) and 1 <= executed[-1] <= 4
    # The folder's own evaluation and settings are untouched (config.json names the last methods run).
    before, after = json.loads(config_json), json.loads((out / "config.json").read_text())
    assert after["n_action_steps"] is None and after["oracle_tracking"] is False
    assert {**after, "methods": before["methods"]} == before
    for m in METHODS:
        assert (out / TASK / "eval" / f"{m}.jsonl").read_bytes() == main_records[m]
    variant = out / "variants" / "H4_oracle"
    results = json.loads((variant / "results.json").read_text())
    assert results["variant"] == "H4_oracle"
    assert results["config"]["n_action_steps"] == 4 and results["config"]["oracle_tracking"] is True
    assert results["tasks"][TASK]["methods"]["hvi"]["episodes"] == n
    # The variant's episodes are paired with the folder's own HVI episodes, seed by seed.
    main_hvi = {r["seed"]: r for r in benchmark.read_records(out / TASK / "eval" / "hvi.jsonl")}
    against = results["tasks"][TASK]["paired_with_main"]["hvi"]
    assert against["pairs"] == n
    grasp = [
        (r["failure"] == "grasp_failure", main_hvi[r["seed"]]["failure"] == "grasp_failure") for r in records
    ]
    assert against["grasp_failure"]["a_only"] == sum(v and not m for v, m in grasp)
    assert against["grasp_failure"]["b_only"] == sum(m and not v for v, m in grasp)
    assert against["r_vis"]["mean"] == pytest.approx(
        np.mean([r["r_vis_mean"] - main_hvi[r["seed"]]["r_vis_mean"] for r in records])
    )
    md = (variant / "results.md").read_text()
    assert "evaluation variant `H4_oracle`" in md and "perfect tracking" in md and "H = 4" in md
    assert "Variant `H4_oracle` against the folder's own evaluation" in md
    assert f"![coverage {TASK}](../../{TASK}/coverage.png)" in md and (out / TASK / "coverage.png").is_file()
    for name in ("r_vis.png", "failures.png"):
        _png_ok(variant / name)
    assert json.loads((out / "results.json").read_text())["variant"] is None


@pytest.mark.slow
def test_viz_of_a_results_folder_replays_the_folders_episode(quick_run, tmp_path, capsys):
    """``egoavflow-viz --results`` runs the folder's episode of a seed: its policy, episode length
    and WidowX start pose, so the recording shows what the benchmark scored."""
    from lerobot_egoavflow.experiments import viz
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    stored = benchmark.read_records(quick_run / TASK / "eval" / "egoavflow.jsonl")[0]
    state = json.loads((quick_run / TASK / "state.json").read_text())
    setup = viz.results_episode_setup(quick_run, TASK)
    assert setup.wx_start_pose is not None and setup.wx_start_pose == state["start_pose"]["gripper_pose"]
    assert setup.episode_length == benchmark.quick_config().episode_length
    assert viz.results_episode_setup(quick_run, TASK, episode_length=5).episode_length == 5

    env = EgoAVFlowEnv(
        TASK, pixels=False, episode_length=setup.episode_length, wx_start_pose=setup.wx_start_pose
    )
    runner = benchmark.PolicyRunner(setup.policy_path, env)

    def as_stored(record):  # the JSON line's content, wall time aside
        record = json.loads(json.dumps(record, default=json_default))
        record.pop("wall_s")
        return record

    replayed = viz.record_episode(runner, tmp_path / "episode.rrd", stored["seed"], "egoavflow").record
    assert as_stored(replayed) == as_stored(stored)
    # A seed's episode is its own, whatever the runner ran before (the policy's IK restarts included).
    assert as_stored(runner.run_episode(stored["seed"], "egoavflow")) == as_stored(stored)

    out = str(tmp_path / "x.rrd")
    argv = ["--results", str(quick_run), "--task", TASK, "--seed", str(stored["seed"]), "--no-images"]
    assert viz.main([*argv, "--out", out]) == 0
    assert f"mean R_vis {stored['r_vis_mean']:.3f}" in capsys.readouterr().out
    assert viz.main(["--results", str(quick_run), "--task", "doll", "--out", out]) == 2
    assert f"{quick_run / 'doll' / 'state.json'} is missing" in capsys.readouterr().err
    assert viz.main(["--results", str(tmp_path), "--out", out]) == 2
    assert f"{tmp_path / 'config.json'} is missing" in capsys.readouterr().err


# ---------------------------------------------------------------------------- robot-policy baselines
def test_baseline_horizon_holds_the_executed_steps():
    from lerobot_egoavflow.experiments.benchmark.baselines import diffusion_horizon

    assert diffusion_horizon(3, 12, 3) == 16  # 2 history steps + 12 executed, a multiple of 8
    assert diffusion_horizon(2, 8, 2) == 12  # 9 -> the next multiple of 4
    assert diffusion_horizon(1, 8, 3) == 8


@pytest.mark.slow  # two passes of LeRobot's dataset tools: about 9 s
def test_points_baseline_dataset_holds_the_flat_points_and_the_gripper_target(tmp_path):
    """The derived training set against its source, frame by frame (by the global index)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from policy_dataset import make_policy_dataset

    from lerobot_egoavflow.experiments.benchmark.baselines import ENV_STATE, baseline_dataset

    src = make_policy_dataset(tmp_path / "src", n_episodes=2, n_frames=10, n_points=3)
    shapes = baseline_dataset(tmp_path / "src", src.repo_id, tmp_path / "pts", "egoavflow/pts", "points")
    assert shapes == {STATE: [10], ENV_STATE: [12], ACTION: [10]}
    dst = LeRobotDataset("egoavflow/pts", root=tmp_path / "pts")
    assert FLOW not in dst.meta.features and "observation.camera_pose" not in dst.meta.features
    src_rows = src.hf_dataset.with_format("numpy")
    dst_rows = dst.hf_dataset.with_format("numpy")
    by_index = {int(i): k for k, i in enumerate(src_rows["index"])}
    k = [by_index[int(i)] for i in dst_rows["index"]]
    flow = np.stack(src_rows[FLOW])[k]
    np.testing.assert_allclose(np.stack(dst_rows[ENV_STATE]), flow.reshape(len(k), -1))
    np.testing.assert_allclose(np.stack(dst_rows[ACTION]), np.stack(src_rows[ACTION])[k, :10])
    np.testing.assert_allclose(np.stack(dst_rows[STATE]), np.stack(src_rows[STATE])[k])
    # Statistics recomputed for what changed (the 10-D action, the flat points).
    np.testing.assert_allclose(dst.meta.stats[ENV_STATE]["mean"], flow.reshape(len(k), -1).mean(0), atol=1e-5)
    np.testing.assert_allclose(
        dst.meta.stats[ACTION]["max"], np.stack(src_rows[ACTION])[:, :10].max(0), atol=1e-6
    )
    with pytest.raises(ValueError, match=r"observation\.images\.ego; convert the demonstrations with video"):
        baseline_dataset(tmp_path / "src", src.repo_id, tmp_path / "img", "egoavflow/img", "images")


class _OracleRobot:
    """A robot-policy baseline that replays the scripted oracle's gripper targets (planned at the
    episode's first observation, from the true start pose)."""

    def __init__(self, env):
        from lerobot_egoavflow.sim.oracle import ScriptedOracle

        self.oracle, self.planned = ScriptedOracle(env, camera=0), False

    def reset(self):
        self.planned = False

    def gripper_target(self, obs):
        if not self.planned:
            self.oracle.reset()
            self.planned = True
        return self.oracle.act()[:10].astype(np.float64)


@pytest.mark.slow
def test_baseline_rollout_replaying_the_oracle_reaches_the_oracles_success(quick_run):
    """Only the robot policy is swapped: a stub that replays the oracle's gripper targets places the
    object as the oracle does, whatever the camera (EgoAVFlow's plan) sees; the criteria follow from
    the record's own per-step visibility."""
    from lerobot_egoavflow.experiments.benchmark.rollout import PolicyRunner
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.oracle import ScriptedOracle

    seed, length = 1, 70  # the oracle places the object at step 60
    oracle_env = EgoAVFlowEnv(TASK, pixels=False, episode_length=length)
    oracle = ScriptedOracle(oracle_env, camera=0)
    oracle_env.reset(seed=seed, options=oracle.reset_options())
    oracle.reset()
    oracle_steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = oracle_env.step(oracle.act())
        oracle_steps += 1
    assert info["task_achieved"], "the oracle places the object on this seed"
    env = EgoAVFlowEnv(TASK, pixels=False, episode_length=length)
    runner = PolicyRunner(stages.trained_policy_dir(quick_run / TASK / "train"), env)
    with pytest.raises(ValueError, match="robot_policy is needed by, and only by"):
        runner.run_episode(seed, "points_diffusion")
    rec = runner.run_episode(seed, "points_diffusion", robot_policy=_OracleRobot(env))
    assert rec["method"] == "points_diffusion" and rec["schema_version"] == SCHEMA_VERSION
    assert rec["task_achieved"] and rec["steps"] == oracle_steps  # placed at the oracle's step
    assert rec["failure"] != "grasp_failure"
    assert all(rp["view_sampling"] == "svdd" for rp in rec["replans"])  # EgoAVFlow's view planning
    fractions = np.asarray(rec["visible_fraction"])
    assert rec["success_object_seen"] == bool(rec["task_achieved"] and np.all(fractions > 0))
    assert rec["success"] == bool(rec["task_achieved"] and np.all(fractions >= rec["in_view_threshold"]))


@pytest.mark.slow
def test_a_trained_baseline_executes_at_most_what_one_plan_holds(quick_run):
    """H of a baseline (LeRobot's diffusion) is bounded by its horizon past the observation window."""
    from lerobot_egoavflow.experiments.benchmark.baselines import DiffusionRobotPolicy

    model = stages.trained_policy_dir(quick_run / TASK / "train_points_diffusion")
    cfg = DiffusionRobotPolicy(model).config
    longest = cfg.horizon - cfg.n_obs_steps + 1
    assert DiffusionRobotPolicy(model, n_action_steps=longest).config.n_action_steps == longest
    with pytest.raises(ValueError, match=rf"must be in \[1, {longest}\] for this diffusion policy"):
        DiffusionRobotPolicy(model, n_action_steps=longest + 1)


def test_live_perception_is_an_evaluation_variant():
    """``--perception live`` evaluates a folder's policies with the live tracker's flow, in its own
    ``eval_live/`` and ``variants/live/``; a folder's config.json keeps the truth."""
    from lerobot_egoavflow.experiments.benchmark.cli import build_parser, config_from_args
    from lerobot_egoavflow.experiments.benchmark.config import (
        EVALUATION_VARIANT_FIELDS,
        BenchmarkConfig,
        eval_dir,
        outputs_dir,
    )

    config = config_from_args(build_parser().parse_args(["--quick", "--perception", "live"]))
    assert config.perception == "live" and config.variant == "live"
    assert eval_dir(Path("out/spray"), config) == Path("out/spray/eval_live")
    assert outputs_dir(Path("out"), config) == Path("out/variants/live")
    assert "perception" in EVALUATION_VARIANT_FIELDS
    assert BenchmarkConfig(oracle_tracking=True, perception="live").variant == "oracle_live"
    assert "live perception" in reports.variant_line(config.to_dict())
    with pytest.raises(ValueError, match="--perception must be 'truth' or 'live'"):
        BenchmarkConfig(perception="rig")


def test_writers_of_one_json_file_at_once_each_replace_it_whole(tmp_path):
    """One benchmark process per task shares the folder's config.json: concurrent writers of one file
    never fail and leave one writer's whole content, and no temporary file behind."""
    from concurrent.futures import ThreadPoolExecutor

    from lerobot_egoavflow.experiments.benchmark.records import write_json

    path = tmp_path / "config.json"
    payloads = [{"writer": k, "data": list(range(2000))} for k in range(4)]

    def write_many(payload: dict) -> None:
        for _ in range(200):
            write_json(path, payload)

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(write_many, payloads))  # re-raises a writer's error
    assert json.loads(path.read_text()) in payloads
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]

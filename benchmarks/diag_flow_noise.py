"""How sensitive a trained EgoAVFlow policy is to error in the flow it reads: a benchmark folder's
policy evaluated on the same seeds with the simulation's flow and with that flow perturbed.

The live tracker's flow differs from the simulation's most for the carried object
(``benchmarks/diag_live_flow.py``: a carried point 5.7 mm median, the rest 2.4 mm), and with it the
policy places the object less than half as often (``docs/results.md``). This asks whether error of that
size alone costs the placing. A condition ``KIND:CARRIED_MM:OTHER_MM`` adds to every query point's
position (marker frame, before the policy's processors; all three sub-models read it) a 3D Gaussian
scaled so that the median distance is ``CARRIED_MM`` for the object's points while the gripper is closed
and ``OTHER_MM`` otherwise: ``jitter`` draws it afresh every step, ``offset`` once per point and episode
(a point tracked at a slightly wrong spot of the surface). ``drop:P`` instead misses each of the carried
object's points with probability ``P`` per step, as a tracker that loses it: its indicator 0 and its
position held from the previous step, so that it lags behind the moving object. ``none`` is the
unperturbed evaluation in the same run; the folder's own records of the same seeds are compared with it
as a check that the run reproduces them. Each condition's outcomes are paired by seed against ``none``
(McNemar). ``live`` evaluates with the live tracker (``perception="live"``) and prints, over the
policy's own episodes, the live flow against the flow the simulation would give (median, 90th
percentile, indicator agreement) for the object's points before the grasp, grasped and seen, grasped
and hidden, and the goal's.

Run: ``python benchmarks/diag_flow_noise.py --results outputs/benchmark_wxai --task toilet_paper
--seeds 0-24 --conditions none jitter:5.7:2.4 offset:5.7:2.4 live``
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

MEDIAN_PER_SIGMA = 1.5382  # the median length of a 3D standard normal vector (chi with 3 dof)


def parse_condition(text: str) -> tuple[str, float, float]:
    """``(kind, a, b)``: ``(none|live, 0, 0)``, ``(jitter|offset, carried_mm, other_mm)``, ``(drop, p, 0)``"""
    parts = text.split(":")
    if parts in (["none"], ["live"]):
        return parts[0], 0.0, 0.0
    if len(parts) == 2 and parts[0] == "drop" and 0.0 <= float(parts[1]) <= 1.0:
        return "drop", float(parts[1]), 0.0
    if len(parts) == 3 and parts[0] in ("jitter", "offset"):
        return parts[0], float(parts[1]), float(parts[2])
    raise ValueError(f"condition {text!r}: expected none, jitter|offset:CARRIED_MM:OTHER_MM or drop:P")


def condition_name(condition: tuple[str, float, float]) -> str:
    kind, a, b = condition
    return {"none": "none", "live": "live", "drop": f"drop {a:g}"}.get(kind, f"{kind} {a:g}/{b:g} mm")


GROUPS = ("object, not grasped", "object, grasped, seen", "object, grasped, hidden", "goal")


class LiveError:
    """``on_step`` of the ``live`` condition: per point-step, the live flow the policy reads against the
    flow the simulation would give it (its truth under the last-valid rule, which the env computes before
    the tracker replaces it), in mm, and whether the two indicators agree, split into :data:`GROUPS` (the
    truth's indicator decides seen or hidden)."""

    def __init__(self, env):
        self.env = env
        self.mm: dict[str, list[float]] = {g: [] for g in GROUPS}
        self.agree: dict[str, list[bool]] = {g: [] for g in GROUPS}

    def __call__(self, t, obs, info, plan, replanned) -> None:
        from lerobot_egoavflow.geometry.se3 import transform_points
        from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

        env = self.env
        simulated_n3 = transform_points(T_MARKER_WORLD, env._held_points)
        seen_n = np.asarray(env._last_visible, dtype=bool)
        live_n4 = np.asarray(obs["flow"], dtype=np.float64)
        mm_n = np.linalg.norm(live_n4[:, :3] - simulated_n3, axis=1) * 1e3
        k, grasped = env.task_spec.n_object_points, bool(info["grasped"])
        for i in range(len(live_n4)):
            if i >= k:
                group = "goal"
            elif not grasped:
                group = "object, not grasped"
            else:
                group = "object, grasped, seen" if seen_n[i] else "object, grasped, hidden"
            self.mm[group].append(float(mm_n[i]))
            self.agree[group].append(bool(live_n4[i, 3] > 0.5) == bool(seen_n[i]))


def parse_seeds(items: list[str]) -> list[int]:
    seeds: list[int] = []
    for item in items:
        lo, _, hi = item.partition("-")
        seeds += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    return seeds


def make_runner(folder: Path, task: str, perception: str = "truth"):
    """The folder's trained policy and an evaluation env as its evaluation stage builds them."""
    from lerobot_egoavflow.experiments.benchmark.rollout import PolicyRunner
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv

    config = json.loads((folder / "config.json").read_text())
    state = json.loads((folder / task / "state.json").read_text())
    start = state.get("start_pose")
    env = EgoAVFlowEnv(
        task,
        pixels=False,
        episode_length=config["episode_length"],
        wx_start_pose=start["gripper_pose"] if start else None,
        perception=perception,
    )

    class PerturbedRunner(PolicyRunner):
        """The benchmark's rollout with the flow observation perturbed by the current condition."""

        condition = ("none", 0.0, 0.0)
        rng = np.random.default_rng(0)
        offset_n3: np.ndarray | None = None
        previous_n4: np.ndarray | None = None  # the flow the policy read on the previous step ("drop")

        def _batch(self, obs: dict) -> dict:
            kind, carried_mm, other_mm = self.condition
            if kind == "drop":
                flow = np.array(obs["flow"], dtype=np.float64)
                k = self.env.task_spec.n_object_points
                if self.previous_n4 is not None and self.env._gripper_closed > 0.5:
                    missed = np.zeros(len(flow), dtype=bool)
                    missed[:k] = self.rng.random(k) < carried_mm
                    flow[missed, :3] = self.previous_n4[missed, :3]
                    flow[missed, 3] = 0.0
                self.previous_n4 = flow
                obs = {**obs, "flow": flow.astype(np.asarray(obs["flow"]).dtype)}
            elif kind != "none":
                flow = np.array(obs["flow"], dtype=np.float64)
                n, k = len(flow), self.env.task_spec.n_object_points
                scale_n = np.full(n, other_mm)
                if self.env._gripper_closed > 0.5:
                    scale_n[:k] = carried_mm
                if kind == "offset":
                    if self.offset_n3 is None:
                        self.offset_n3 = self.rng.standard_normal((n, 3))
                    unit_n3 = self.offset_n3
                else:
                    unit_n3 = self.rng.standard_normal((n, 3))
                flow[:, :3] += unit_n3 * (scale_n / MEDIAN_PER_SIGMA * 1e-3)[:, None]
                obs = {**obs, "flow": flow.astype(np.asarray(obs["flow"]).dtype)}
            return super()._batch(obs)

    model = Path(state["train"]["checkpoint"])
    return PerturbedRunner(model, env), config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--results", type=Path, required=True, help="a benchmark folder (egoavflow-benchmark --out)"
    )
    parser.add_argument("--task", default="toilet_paper")
    parser.add_argument("--seeds", nargs="+", default=["0-24"], help="seeds or ranges, e.g. 0-24")
    parser.add_argument("--conditions", nargs="+", default=["none", "jitter:5.7:2.4", "offset:5.7:2.4"])
    parser.add_argument("--method", default="egoavflow", choices=("egoavflow", "hvi"))
    parser.add_argument("--out", type=Path, default=None, help="write every record here (.jsonl)")
    args = parser.parse_args()

    import torch
    from tqdm import tqdm

    from lerobot_egoavflow.experiments.benchmark.records import read_records
    from lerobot_egoavflow.experiments.benchmark.statistics import compare_methods

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    conditions = [parse_condition(c) for c in args.conditions]
    if conditions[0][0] != "none":
        conditions.insert(0, ("none", 0.0, 0.0))
    seeds = parse_seeds(args.seeds)
    runner, _ = make_runner(args.results, args.task)
    live_runner = live_error = None
    records: dict[str, list] = {}
    out = args.out.open("w") if args.out else None
    for ci, cond in enumerate(conditions):
        name = condition_name(cond)
        records[name] = []
        for seed in tqdm(seeds, desc=name):
            if cond[0] == "live":
                if live_runner is None:
                    live_runner, _ = make_runner(args.results, args.task, perception="live")
                    live_error = LiveError(live_runner.env)
                rec = live_runner.run_episode(seed, args.method, on_step=live_error)
            else:
                runner.condition = cond
                runner.rng = np.random.default_rng([seed, ci])
                runner.offset_n3 = runner.previous_n4 = None
                rec = runner.run_episode(seed, args.method)
            rec["condition"] = name
            records[name].append(rec)
            if out:
                out.write(json.dumps(rec) + "\n")
                out.flush()

    folder_records = read_records(args.results / args.task / "eval" / f"{args.method}.jsonl")
    mine = records["none"]
    same = compare_methods(mine, folder_records)
    by_seed = {r["seed"]: r for r in folder_records}
    match = sum(
        a["task_achieved"] == by_seed[a["seed"]]["task_achieved"]
        and abs(a["r_vis_mean"] - by_seed[a["seed"]]["r_vis_mean"]) < 1e-9
        for a in mine
        if a["seed"] in by_seed
    )
    print(f"\n{args.task}, {args.method}, {len(seeds)} seeds; torch threads {torch.get_num_threads()}")
    print(f"'none' reproduces the folder's records on {match} of {same['pairs']} seeds")
    print("| condition | placed | in the image | grasp failures | mean R_vis | placed vs none (p) |")
    print("|---|---|---|---|---|---|")
    for name, recs in records.items():
        placed = sum(bool(r["task_achieved"]) for r in recs)
        in_image = sum(bool(r["success_in_image"]) for r in recs)
        grasp = sum(r["failure"] == "grasp_failure" for r in recs)
        r_vis = float(np.mean([r["r_vis_mean"] for r in recs]))
        if name == "none":
            vs = ""
        else:
            c = compare_methods(recs, mine)["placed"]
            vs = f"{c['a_only']} / {c['b_only']} ({c['p_value']:.2g})"
        print(f"| {name} | {placed} | {in_image} | {grasp} | {r_vis:.3f} | {vs} |")

    if live_error is not None:
        print("\nlive flow against the simulation's flow, the policy's own episodes:")
        print("| points | point-steps | median mm | p90 mm | indicator agreement |")
        print("|---|---|---|---|---|")
        for group in GROUPS:
            mm = np.asarray(live_error.mm[group])
            if len(mm):
                agree = float(np.mean(live_error.agree[group]))
                median, p90 = np.median(mm), np.percentile(mm, 90)
                print(f"| {group} | {len(mm)} | {median:.1f} | {p90:.1f} | {agree:.1%} |")


if __name__ == "__main__":
    main()

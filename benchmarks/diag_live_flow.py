"""Where the live flow's error comes from: ``perception="live"`` against the simulation's truth.

Runs scripted-oracle episodes with the live tracker and, per point-step, compares the live flow with
the truth: the position error while both see a point (split by how the point was found: LK from its
template, or its predicted pixel alone), and the indicator disagreements split into misses (truth
visible, live not) and false sightings (live seen, truth occluded or out of the image). ``--per-step``
prints each tick's indicators, errors (mm), pixel errors, motion hypotheses (``live_flow.MOTIONS``
index), support counts and the estimated against the true motion (mm).

Run: ``python benchmarks/diag_live_flow.py --task spray --seeds 1000 1001 --steps 40``.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from lerobot_egoavflow.geometry.se3 import transform_points
from lerobot_egoavflow.perception.live_flow import LiveFlow, LiveFlowConfig


def run_episode(task: str, seed: int, steps: int, size: tuple[int, int], config: LiveFlowConfig | None):
    from lerobot_egoavflow.sim.egoavflow_env import EgoAVFlowEnv
    from lerobot_egoavflow.sim.oracle import ScriptedOracle
    from lerobot_egoavflow.sim.scene import T_MARKER_WORLD

    env = EgoAVFlowEnv(task, image_size=size, pixels=False, perception="live")
    oracle = ScriptedOracle(env, "oracle")
    obs, _ = env.reset(seed=seed, options=oracle.reset_options())
    if config is not None:  # restart with the configuration under test from the same annotation
        env._live = LiveFlow(env.camera, transform_points(T_MARKER_WORLD, env._held_points), config)
        obs = env._observation()
    oracle.reset()
    rows = []
    previous = None
    for t in range(steps):
        truth = transform_points(T_MARKER_WORLD, env.task_spec.points_world(env.object_pose_world()))
        live = env._live
        true_motion = (
            np.zeros(len(truth)) if previous is None else np.linalg.norm(truth - previous, axis=1) * 1e3
        )
        previous = truth
        rows.append(
            {
                "t": t,
                "true_motion_mm": true_motion,
                "truth": truth,
                "visible": env._last_visible.copy(),
                "in_image": env._last_in_image.copy(),
                "flow": obs["flow"].copy(),
                "tracked": live.tracked.copy(),
                "uv": live.uv.copy(),
                "hypothesis": live.hypothesis.copy(),
                "supports": np.bincount(live.support_owner, minlength=len(truth)),
                "motion_mm": np.linalg.norm(live._motion, axis=1) * 1e3,
                "truth_uv": env.camera.project(
                    transform_points(np.linalg.inv(T_MARKER_WORLD @ env.T_world_cam()), truth)
                )[0],
            }
        )
        obs, _, terminated, truncated, _ = env.step(oracle.act())
        if terminated or truncated:
            break
    return rows


def summarise(rows: list[dict]) -> dict[str, float]:
    err, err_tracked, err_fresh = [], [], []
    agree = total = miss = false_occluded = false_outside = 0
    for r in rows:
        seen = r["flow"][:, 3] > 0.5
        vis = r["visible"]
        both = seen & vis
        e = np.linalg.norm(r["flow"][:, :3] - r["truth"], axis=1)
        err += list(e[both])
        err_tracked += list(e[both & r["tracked"]])
        err_fresh += list(e[both & ~r["tracked"]])
        agree += int((seen == vis).sum())
        total += len(vis)
        miss += int((vis & ~seen).sum())
        false_occluded += int((seen & ~vis & r["in_image"]).sum())
        false_outside += int((seen & ~r["in_image"]).sum())

    def med(x):
        return float(np.median(x)) * 1e3 if x else float("nan")

    return {
        "median_mm": med(err),
        "p90_mm": float(np.percentile(err, 90)) * 1e3 if err else float("nan"),
        "median_tracked_mm": med(err_tracked),
        "n_tracked": len(err_tracked),
        "median_fresh_mm": med(err_fresh),
        "n_fresh": len(err_fresh),
        "agreement": agree / max(total, 1),
        "miss": miss / max(total, 1),
        "false_occluded": false_occluded / max(total, 1),
        "false_outside": false_outside / max(total, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="spray")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    parser.add_argument("--set", nargs="*", default=[], help="LiveFlowConfig overrides, name=value")
    parser.add_argument("--per-step", action="store_true")
    args = parser.parse_args()
    config = None
    if args.set:
        kw = {}
        for item in args.set:
            k, v = item.split("=")
            kw[k] = type(getattr(LiveFlowConfig(), k))(eval(v)) if k != "lk" else v
        config = replace(LiveFlowConfig(), **kw)
    all_rows = []
    for seed in args.seeds:
        rows = run_episode(args.task, seed, args.steps, tuple(args.size), config)
        s = summarise(rows)
        all_rows += rows
        print(seed, " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items()))
        if args.per_step:
            for r in rows:
                seen = (r["flow"][:, 3] > 0.5).astype(int)
                e = np.linalg.norm(r["flow"][:, :3] - r["truth"], axis=1) * 1e3
                px = np.linalg.norm(r["uv"] - r["truth_uv"], axis=1)
                print(
                    f"  t={r['t']:2d} vis={''.join(map(str, r['visible'].astype(int)))} "
                    f"seen={''.join(map(str, seen))} lk={''.join(map(str, r['tracked'].astype(int)))} "
                    f"err={np.round(e).astype(int).tolist()} px={np.round(px, 1).tolist()} "
                    f"hyp={''.join(map(str, r['hypothesis']))} sup={r['supports'].tolist()} "
                    f"mot={np.round(r['motion_mm']).astype(int).tolist()} "
                    f"true_mot={np.round(r['true_motion_mm']).astype(int).tolist()}"
                )
    s = summarise(all_rows)
    print("all", " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items()))


if __name__ == "__main__":
    main()

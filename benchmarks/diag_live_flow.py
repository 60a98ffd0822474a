"""Where the live flow's error comes from: ``perception="live"`` against the simulation's truth.

Runs scripted-oracle episodes with the live tracker and, per point-step, compares the live flow with
the truth: the position error while both see a point (split by how the point was found: LK from its
template, or its predicted pixel alone), and the indicator disagreements split into misses (truth
visible, live not) and false sightings (live seen, truth occluded or out of the image). The misses are
broken down by the rule that dropped the point (``live_flow.LOST_BY``, and which LK checks rejected
it), by its history (lost this tick, never found again, just reappeared) and by its situation (gripper
closed, object moving, image edge, near the gripper, carried). Then what pi_r reads: the live flow
against the flow the simulation would give it (the truth under the last-valid rule), split into
carried points seen, carried points hidden and the rest; the last line is ``LiveFlow.step``'s time per
tick. ``--per-step`` prints each tick's indicators, errors (mm), pixel errors, the tracker's
internal estimate's error (mm), motion hypotheses (``live_flow.MOTIONS`` index), support counts, the
estimated against the true motion (mm), and every miss.

Settings are chosen on seeds 1000-1004 and 1008-1015; tests/test_perception.py holds out 1005-1007.

Run: ``python benchmarks/diag_live_flow.py --task spray --seeds 1000 1001 --steps 40``; with
``--baseline rigid_reacquire=False`` the same seeds also run without that rule first (any
``LiveFlowConfig`` overrides), and the last line is ``LiveFlow.step``'s time against theirs in the
same run.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from lerobot_egoavflow.flow3d import hold_last_valid
from lerobot_egoavflow.geometry.se3 import transform_points
from lerobot_egoavflow.perception.live_flow import (
    LK_CORRECTION,
    LK_FB,
    LK_STATUS,
    LOST_BY,
    LOW_NCC,
    LiveFlow,
    LiveFlowConfig,
)

EDGE_PX = 20  # a true pixel this close to the border counts as "at the edge" in the breakdown
NEAR_GRIPPER_M = 0.06  # a true point this close to the WidowX's tool counts as "at the gripper"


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
    # LiveFlow.step's own time per tick (the tick of t=0 ran inside reset, untimed).
    timings = [float("nan")]
    live_step = env._live.step

    def timed_step(*args, **kwargs):
        start = time.perf_counter()
        out = live_step(*args, **kwargs)
        timings.append(time.perf_counter() - start)
        return out

    env._live.step = timed_step
    rows = []
    previous = None
    for t in range(steps):
        truth = transform_points(T_MARKER_WORLD, env.task_spec.points_world(env.object_pose_world()))
        live = env._live
        tool = T_MARKER_WORLD @ env.scene.body_pose(env.wx.tool_body)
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
                "estimate_mm": np.linalg.norm(live._estimate - truth, axis=1) * 1e3,
                "lost_by": live.lost_by.copy(),
                "lk_rejects": live.lk_rejects.copy(),
                "depth_residual_mm": live.depth_residual * 1e3,
                "carried": live.carried.copy(),
                "gripper_closed": bool(env._gripper_closed > 0.5),
                "gripper_mm": np.linalg.norm(truth - tool[:3, 3], axis=1) * 1e3,
                "step_s": timings[-1],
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


CARRIED_MM = 150.0  # a point within this of the closed gripper counts as carried (by the truth)


def against_simulated_flow(rows: list[dict]) -> dict[str, list[float]]:
    """What pi_r reads: one episode's live flow against the flow the simulation would give it (the truth
    under the last-valid rule of the env's indicator, its first step counted as seen), in mm, split into
    carried points the env sees, carried points it does not, and the rest."""
    truth = np.stack([r["truth"] for r in rows])
    visible = np.stack([r["visible"] for r in rows])
    visible[0] = True
    simulated = hold_last_valid(truth, visible)
    out: dict[str, list[float]] = {"carried, seen": [], "carried, hidden": [], "the rest": []}
    for t, r in enumerate(rows):
        d = np.linalg.norm(r["flow"][:, :3] - simulated[t], axis=1) * 1e3
        carried = r["gripper_closed"] & (r["gripper_mm"] < CARRIED_MM)
        for i, di in enumerate(d):
            key = ("carried, seen" if visible[t, i] else "carried, hidden") if carried[i] else "the rest"
            out[key].append(float(di))
    return out


HISTORY = ("never_seen", "reappeared", "lost_now", "still_lost")


def misses(rows: list[dict], size: tuple[int, int]) -> list[dict]:
    """Every point-step of one episode that the truth sees and the live flow does not, with why the
    tracker dropped it (``LiveFlow.lost_by`` and ``lk_rejects``) and its situation: its history
    (``HISTORY``: never seen live before; the truth hid it on the previous tick; both saw it on the
    previous tick; the truth saw it and the tracker did not), the gripper closed, the object moving
    (more than 2 mm since the last tick), the true pixel within ``EDGE_PX`` of the border, the true
    point within ``NEAR_GRIPPER_M`` of the WidowX's tool."""
    h, w = size
    out = []
    ever_seen = np.zeros(len(rows[0]["visible"]), dtype=bool)
    for k, r in enumerate(rows):
        seen = r["flow"][:, 3] > 0.5
        prev = rows[k - 1] if k else None
        for i in np.flatnonzero(r["visible"] & ~seen):
            if not ever_seen[i]:
                history = "never_seen"
            elif prev is None or not prev["visible"][i]:
                history = "reappeared"
            elif prev["flow"][i, 3] > 0.5:
                history = "lost_now"
            else:
                history = "still_lost"
            u, v = r["truth_uv"][i]
            out.append(
                {
                    "t": r["t"],
                    "point": int(i),
                    "lost_by": LOST_BY[r["lost_by"][i]],
                    "lk_rejects": int(r["lk_rejects"][i]),
                    "depth_residual_mm": float(r["depth_residual_mm"][i]),
                    "history": history,
                    "closed": r["gripper_closed"],
                    "moving": bool(r["true_motion_mm"][i] > 2.0),
                    "edge": bool(min(u, v, w - 1 - u, h - 1 - v) < EDGE_PX),
                    "at_gripper": bool(r["gripper_mm"][i] < NEAR_GRIPPER_M * 1e3),
                    "carried": bool(r["carried"][i]),
                }
            )
        ever_seen |= seen
    return out


def print_breakdown(records: list[dict], n_point_steps: int) -> None:
    """The misses counted by rule and history, by LK's rejecting rules, and by situation."""
    print(f"visible but lost: {len(records)} of {n_point_steps} point-steps")
    if not records:
        return
    print("  rule \\ history  " + " ".join(f"{c:>10s}" for c in HISTORY) + "      total")
    for reason in LOST_BY[1:]:
        counts = [sum(m["lost_by"] == reason and m["history"] == c for m in records) for c in HISTORY]
        if sum(counts):
            print(f"  {reason:15s} " + " ".join(f"{c:10d}" for c in counts) + f" {sum(counts):10d}")
    bits = {"lk_status": LK_STATUS, "fb": LK_FB, "correction": LK_CORRECTION, "low_ncc": LOW_NCC}
    lk = [m for m in records if m["lost_by"] == "lk_lost"]
    print(
        "  lk_lost, rejected by: "
        + ", ".join(f"{k} {sum(bool(m['lk_rejects'] & b) for m in lk)}" for k, b in bits.items())
    )
    jumps = [m["depth_residual_mm"] for m in records if m["lost_by"] == "depth_jump"]
    if jumps:
        print(
            "  depth_jump residuals (mm, measured - predicted): "
            f"{np.round(sorted(jumps)).astype(int).tolist()}"
        )
    flags = ("closed", "moving", "edge", "at_gripper", "carried")
    print("  situation: " + ", ".join(f"{f} {sum(m[f] for m in records)}" for f in flags))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="spray")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    parser.add_argument("--set", nargs="*", default=[], help="LiveFlowConfig overrides, name=value")
    parser.add_argument(
        "--baseline",
        nargs="*",
        default=None,
        help="also run these overrides of the configuration under test on the same seeds first and print "
        "their agreement, error and LiveFlow.step time beside it (e.g. nearest_surface=False)",
    )
    parser.add_argument("--per-step", action="store_true")
    args = parser.parse_args()
    config = _config(args.set)
    if args.baseline is not None:
        base = replace(config or LiveFlowConfig(), **_overrides(args.baseline))
        base_rows = [
            r for seed in args.seeds for r in run_episode(args.task, seed, args.steps, tuple(args.size), base)
        ]
        s = summarise(base_rows)
        print(
            "baseline", " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items())
        )
        base_ms = _step_ms(base_rows)
        print(
            f"baseline LiveFlow.step: median {np.median(base_ms):.1f} ms, "
            f"90th percentile {np.percentile(base_ms, 90):.1f} ms"
        )
    all_rows, all_misses = [], []
    pi_r_view: dict[str, list[float]] = {}
    for seed in args.seeds:
        rows = run_episode(args.task, seed, args.steps, tuple(args.size), config)
        s = summarise(rows)
        all_rows += rows
        for key, d in against_simulated_flow(rows).items():
            pi_r_view.setdefault(key, []).extend(d)
        episode_misses = misses(rows, tuple(args.size))
        all_misses += [{"seed": seed, **m} for m in episode_misses]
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
                    f"est={np.round(r['estimate_mm']).astype(int).tolist()} "
                    f"hyp={''.join(map(str, r['hypothesis']))} sup={r['supports'].tolist()} "
                    f"mot={np.round(r['motion_mm']).astype(int).tolist()} "
                    f"true_mot={np.round(r['true_motion_mm']).astype(int).tolist()}"
                )
            for m in episode_misses:
                print(
                    f"  miss t={m['t']:2d} point {m['point']}: {m['lost_by']} (lk bits {m['lk_rejects']}, "
                    f"depth {m['depth_residual_mm']:+.0f} mm) {m['history']}"
                    + "".join(f" {f}" for f in ("closed", "moving", "edge", "at_gripper", "carried") if m[f])
                )
    s = summarise(all_rows)
    print("all", " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items()))
    print_breakdown(all_misses, sum(len(r["visible"]) for r in all_rows))
    print("pi_r's input, the live flow against the simulation's (truth, last-valid rule), mm:")
    for key, d in pi_r_view.items():
        if d:
            print(
                f"  {key}: {len(d)} point-steps, median {np.median(d):.1f}, "
                f"90th percentile {np.percentile(d, 90):.1f}"
            )
    step_ms = _step_ms(all_rows)
    print(
        f"LiveFlow.step: median {np.median(step_ms):.1f} ms, "
        f"90th percentile {np.percentile(step_ms, 90):.1f} ms per tick"
    )
    if args.baseline is not None:
        print(
            "LiveFlow.step against the baseline (same run): "
            f"median x{np.median(step_ms) / np.median(base_ms):.2f}, "
            f"90th percentile x{np.percentile(step_ms, 90) / np.percentile(base_ms, 90):.2f}"
        )


def _overrides(items: list[str]) -> dict:
    """``name=value`` strings as LiveFlowConfig keyword arguments."""
    kw = {}
    for item in items:
        k, v = item.split("=")
        kw[k] = type(getattr(LiveFlowConfig(), k))(eval(v)) if k != "lk" else v
    return kw


def _config(items: list[str]) -> LiveFlowConfig | None:
    return replace(LiveFlowConfig(), **_overrides(items)) if items else None


def _step_ms(rows: list[dict]) -> np.ndarray:
    step_ms = np.array([r["step_s"] for r in rows]) * 1e3
    return step_ms[np.isfinite(step_ms)]


if __name__ == "__main__":
    main()

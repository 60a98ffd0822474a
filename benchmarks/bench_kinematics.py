"""Benchmark: IK for one 24-step horizon and the posed WidowX mesh, as the sampler needs per replan.

Measured after warm-up, median of repeats, on the CPU (2 cores; one torch intra-op thread, see
--threads). Prints milliseconds and ratios against the straightforward mesh baseline (one FK call
per configuration, every link primitive copied and transformed on its own, then concatenated)
measured in the same run.
Target: IK + posed mesh under 30 ms together.

Run: ``python benchmarks/bench_kinematics.py [--repeats 30] [--threads 2]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import trimesh

from lerobot_egoavflow.robots import WIDOWX_250S, Z1_D435, RobotKinematics

HORIZON = 24  # predicted steps per replan (the paper's T)
EXECUTED = 8  # steps executed before the next replan: the next horizon starts 8 steps later


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def smooth_joint_path(kin: RobotKinematics, n: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth joint trajectory inside the limits (what a policy's gripper poses look like to IK)."""
    lo, hi = kin.config.lower + 0.3, kin.config.upper - 0.3
    a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
    s = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, n))[:, None]
    return a + s * (b - a) + 0.05 * np.sin(np.linspace(0, 6, n))[:, None]


def baseline_meshes(kin: RobotKinematics, q_bd: np.ndarray, primitives) -> list[trimesh.Trimesh]:
    """The straightforward way: FK per configuration, each primitive copied and moved, concatenated."""
    meshes = []
    for q in q_bd:
        T_link = kin.forward_all(q[None])
        parts = []
        for link, mesh in primitives:
            part = mesh.copy()
            part.apply_transform(T_link[link][0])
            parts.append(part)
        meshes.append(trimesh.util.concatenate(parts))
    return meshes


def bench_ik(kin: RobotKinematics, rng: np.random.Generator, repeats: int) -> dict[str, float]:
    path_q = smooth_joint_path(kin, HORIZON + EXECUTED, rng)
    T_path = kin.forward(path_q)
    prev_goals, goals = T_path[:HORIZON], T_path[EXECUTED:]
    prev = kin.inverse(prev_goals)  # the previous replan's solution
    warm = np.concatenate([prev.q[EXECUTED:], np.repeat(prev.q[-1:], EXECUTED, axis=0)])
    res_warm = kin.inverse(goals, q_init_bd=warm)
    res_cold = kin.inverse(goals)
    return {
        "warm_ms": median_ms(lambda: kin.inverse(goals, q_init_bd=warm), repeats),
        "cold_ms": median_ms(lambda: kin.inverse(goals), repeats),
        "warm_converged": float(res_warm.converged.mean()),
        "cold_converged": float(res_cold.converged.mean()),
        "q": res_warm.q,
    }


def bench_mesh(kin: RobotKinematics, q_bd: np.ndarray, repeats: int) -> dict[str, float]:
    primitives = kin.primitive_meshes
    for _ in range(3):  # warm-up
        baseline_meshes(kin, q_bd, primitives)
        kin.posed_mesh(q_bd)
    return {
        "vertices_ms": median_ms(lambda: (kin.posed_vertices(q_bd), kin.faces), repeats),
        "mesh_ms": median_ms(lambda: kin.posed_mesh(q_bd), repeats),
        "baseline_ms": median_ms(lambda: baseline_meshes(kin, q_bd, primitives), max(3, repeats // 3)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    # One intra-op thread: the tensors are tiny (24 x 9 configurations), and a second thread on a shared
    # 2-core machine only waits for the other core (measured here: 8 ms with 1 thread, up to 200 ms with 2).
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)

    for config in (WIDOWX_250S, Z1_D435):
        kin = RobotKinematics(config)
        kin.inverse(kin.reachable_random_poses(HORIZON, rng)[1])  # warm-up (first solve is slow)
        ik = bench_ik(kin, rng, args.repeats)
        print(
            f"{config.name}: IK {HORIZON} poses warm-started {ik['warm_ms']:.1f} ms "
            f"(converged {ik['warm_converged']:.0%}), cold {ik['cold_ms']:.1f} ms "
            f"(converged {ik['cold_converged']:.0%})"
        )
        if config is not WIDOWX_250S:
            continue
        mesh = bench_mesh(kin, ik["q"], args.repeats)
        print(
            f"{config.name}: posed mesh x{HORIZON} ({kin.faces.shape[0]} faces each): "
            f"posed_vertices+faces {mesh['vertices_ms']:.2f} ms, posed_mesh {mesh['mesh_ms']:.2f} ms, "
            f"per-link baseline {mesh['baseline_ms']:.1f} ms "
            f"(x{mesh['baseline_ms'] / mesh['vertices_ms']:.0f} and "
            f"x{mesh['baseline_ms'] / mesh['mesh_ms']:.0f} faster)"
        )
        total_warm = ik["warm_ms"] + mesh["vertices_ms"]
        total_cold = ik["cold_ms"] + mesh["vertices_ms"]
        verdict = "OK" if total_warm < 30.0 else "OVER"
        print(
            f"{config.name}: IK + posed vertices per replan: warm {total_warm:.1f} ms, "
            f"cold {total_cold:.1f} ms (target < 30 ms warm: {verdict})"
        )


if __name__ == "__main__":
    main()

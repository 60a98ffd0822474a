"""Simulation of the paper's section V setup in MuJoCo (CPU, ray-cast images; see docs/simulation.md).

* :mod:`.scene` -- table, ChArUco board, the WidowX and the Z1 + D435 from their URDFs, fixtures, objects.
* :mod:`.tasks` -- the four occlusion tasks (spray, doll, toilet_paper, towel).
* :mod:`.camera_render` -- colour, depth and line-of-sight tests with ``mujoco.mj_multiRay``.
* :mod:`.egoavflow_env` -- the gymnasium env behind ``lerobot-eval --env.type=egoavflow``.
* :mod:`.viewpoints`, :mod:`.oracle` -- camera viewpoints, the scripted oracle, the fixed-camera baseline.
* :mod:`.human_demos`, :mod:`.demos` -- egocentric human demonstrations, ``egoavflow-sim-demos``.
"""

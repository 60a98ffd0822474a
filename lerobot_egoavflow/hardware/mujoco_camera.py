"""A MuJoCo-rendered camera behind LeRobot's ``Camera`` interface: the D435 of a simulated Z1.

It renders a camera of a scene a running MuJoCo backend published (``z1.MUJOCO_SCENES``), colour
as (H, W, 3) uint8 and, like LeRobot's RealSense camera, depth as (H, W, 1) uint16 millimetres.
Rendering uses MuJoCo's OpenGL renderer (``MUJOCO_GL=egl`` headless); a task scene
(``--robot.z1.mujoco_task``) is rendered by the sim env's ray-cast camera instead, with the D435's
intrinsics scaled to the configured 4:3 size (:meth:`RigTaskScene.camera`) and the objects' printed
texture the live tracker locks on to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.cameras import Camera, CameraConfig


@CameraConfig.register_subclass("egoavflow_mujoco")
@dataclass
class MujocoCameraConfig(CameraConfig):
    # Name of the published MuJoCo scene (a z1 robot's `mujoco_scene`).
    scene: str = "z1"
    # Camera name in that scene's model.
    camera: str = "d435"
    # Render depth as well (read with `read_depth`), like the RealSense config's `use_depth`.
    use_depth: bool = True

    def __post_init__(self) -> None:
        self.fps = 30 if self.fps is None else self.fps
        self.width = 640 if self.width is None else self.width
        self.height = 480 if self.height is None else self.height


class MujocoCamera(Camera):
    def __init__(self, config: MujocoCameraConfig):
        super().__init__(config)
        self.config = config
        self._renderer = None
        self._scene = None

    def __str__(self) -> str:
        return f"MujocoCamera({self.config.scene}/{self.config.camera})"

    @property
    def is_connected(self) -> bool:
        return self._renderer is not None

    @staticmethod
    def find_cameras() -> list[dict[str, Any]]:
        import mujoco

        from lerobot_egoavflow.hardware.z1 import MUJOCO_SCENES

        found = []
        for scene, published in MUJOCO_SCENES.items():
            if published.task_scene is not None:
                found.append({"type": "egoavflow_mujoco", "id": f"{scene}/d435"})
                continue
            model = published.model
            for i in range(model.ncam):
                found.append({"type": "egoavflow_mujoco", "id": f"{scene}/{mujoco.mj_id2name(model, 7, i)}"})
        return found

    def connect(self, warmup: bool = True) -> None:
        import mujoco

        from lerobot_egoavflow.hardware.z1 import MUJOCO_SCENES

        if self.config.scene not in MUJOCO_SCENES:
            raise ConnectionError(
                f"{self}: no MuJoCo scene {self.config.scene!r} is running (connect a z1 robot with "
                f"backend=mujoco first); running: {sorted(MUJOCO_SCENES)}"
            )
        scene = MUJOCO_SCENES[self.config.scene]
        if scene.task_scene is not None:
            if self.config.camera != "d435":
                raise ValueError(f"{self}: a task scene has one camera, 'd435'")
            scene.task_scene.camera(self.width, self.height)  # a 4:3 size, or a clear error
            self._renderer = scene.task_scene
        else:
            if mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_CAMERA, self.config.camera) < 0:
                raise ValueError(f"{self}: the scene has no camera {self.config.camera!r}")
            self._renderer = mujoco.Renderer(scene.model, self.height, self.width)
        self._scene = scene
        if warmup:
            self.read()

    def _render(self, depth: bool) -> np.ndarray:
        if not self.is_connected:
            raise ConnectionError(f"{self} is not connected")
        if self._scene.task_scene is not None:
            rgb, depth_m = self._scene.task_scene.render(self.width, self.height)
            return depth_m if depth else rgb
        _, data, lock, _ = self._scene
        with lock:
            self._renderer.update_scene(data, camera=self.config.camera)
        if depth:
            self._renderer.enable_depth_rendering()
        try:
            return self._renderer.render()
        finally:
            self._renderer.disable_depth_rendering()

    def read(self, color_mode=None) -> np.ndarray:
        return self._render(depth=False).copy()

    def read_depth(self, timeout_ms: int = 200) -> np.ndarray:
        if not self.config.use_depth:
            raise RuntimeError(f"{self}: depth is not enabled (use_depth=False)")
        depth_m = self._render(depth=True)
        return np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)[..., None]

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        if self._renderer is not None and self._scene.task_scene is None:
            self._renderer.close()
        self._renderer = None
        self._scene = None

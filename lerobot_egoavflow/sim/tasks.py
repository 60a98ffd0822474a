"""The four occlusion tasks of the simulation (paper section V: spray, doll, toilet paper, towel).

Each task moves one object from a *start fixture* to a *goal fixture* whose occluders leave
complementary sets of viewpoints (the paper's point: no fixed camera keeps the object visible):

* ``shelf``: a low board on two side panels, open towards the WidowX and away from it. Its board
  hides the object from above, its panels from the sides: only low views along its axis see in
  (spray and towel: a lower board, see ``_TASKS``).
* ``crate``: a basket whose far and side rims stand well above the object (a low lip on the WidowX
  side lets the gripper in): only views from above see in.
* ``drawer``: an open drawer pulled out of a cabinet towards the WidowX; the cabinet front and the
  drawer's sides hide the object from low views: again only views from above.

| task | object | from | to |
|---|---|---|---|
| spray | spray bottle | shelf (left) | crate (right) |
| doll | doll | drawer (right) | shelf (left) |
| toilet_paper | toilet paper roll | crate (left) | shelf (right) |
| towel | folded towel | shelf (far right) | drawer (left) |

A camera that sees under a shelf is low; one that sees into a crate or drawer is high; the moving
camera has to go from one to the other while the arm carries the object. The arm itself and the
object's far side occlude points on the way.

Geometry is in the world frame of :mod:`lerobot_egoavflow.sim.scene` (z up, table top at 0). Each
fixture has a local frame whose x axis points from the WidowX's side of the table towards the camera
arm's (world -y; the direction the gripper approaches in); every grasp is a side grasp with the
tool's x along the object's x, z up.
Query points: ``K = 4`` on the object (its top and far side, where the tracker would be seeded) and
2 on the goal, ``N = 6`` as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_egoavflow.geometry.se3 import make_transform
from lerobot_egoavflow.robots.config import Z1_D435
from lerobot_egoavflow.sim.scene import Fixture, Geom, ObjectModel

TASK_NAMES = ("spray", "doll", "toilet_paper", "towel")

# Fixture sites (world x, y), beside the board, about halfway between the two arms. "far_right" lies
# 6 cm farther out than "right": the towel's grasp, 3.5 cm above the table, needs the WidowX AI
# stretched further than the taller objects' (at "right" its wrist pitch ``joint_3`` hits its +pi/2
# limit on a quarter of the start jitter's extremes; here IK reaches the grasp and the goal over all
# of them with 0.05 rad to spare, tests/test_sim_oracle.py).
_SITES = {"left": (-0.22, -0.2), "right": (0.38, -0.2), "far_right": (0.44, -0.2)}
_WOOD = (0.55, 0.38, 0.24, 1.0)
_PANEL = (0.85, 0.83, 0.78, 1.0)
_CRATE = (0.25, 0.45, 0.35, 1.0)
# Half height of the gripper body below / above the tool point: the larger of the two arms' (the
# WidowX AI's carriage housing is 62 mm high, the WidowX 250's gripper 35 mm).
_GRIPPER_HALF_HEIGHT = 0.031
# Inner half width of crates and drawers across the approach: the WidowX AI's carriage housing is
# 188 mm wide (the WidowX 250's finger bar 100 mm), so it enters with 16 mm to spare on each side.
_FIXTURE_INNER_HALF_WIDTH = 0.11
_FLOOR = 0.01  # thickness of crate / drawer floors


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


@dataclass(frozen=True)
class TaskObject:
    """A task object with its grasp and its query points (object frame: bottom centre, z up)."""

    model: ObjectModel
    height: float  # metres, top of the object above its bottom
    grasp_height: float  # height of the grasp point above the bottom
    grasp_width: float  # object width between the fingers, metres
    points: np.ndarray  # (K, 3) query points in the object frame
    round: bool = False  # rotationally symmetric about z: any grasp yaw works
    grasp_x: float = 0.0  # grasp point along the object's x (near its back edge for long objects)

    @property
    def grasp_point(self) -> np.ndarray:
        """The grasp point in the object frame (where the WidowX tool point holds it)."""
        return np.array([self.grasp_x, 0.0, self.grasp_height])


@dataclass(frozen=True)
class FixtureSlot:
    """Where an object stands in a fixture, and how the gripper gets in and out."""

    kind: str  # "shelf" | "crate" | "drawer"
    T_world_slot: np.ndarray  # (4, 4) object base pose at the slot (x along the fixture axis)
    clear_height: float  # tool height at which the held object clears the fixture (shelf: lifted inside)
    inside_half_xy: tuple[float, float]  # half extents of the slot region counted as "in the fixture"
    inside_max_z: float  # highest object base height counted as inside (on the floor, not on top)
    lift: float | None = None  # how far the oracle lifts the object inside a shelf, m; None: its default

    @property
    def yaw(self) -> float:
        return yaw_of(self.T_world_slot)

    def local_to_world(self, p_local: np.ndarray) -> np.ndarray:
        return self.T_world_slot[:3, :3] @ np.asarray(p_local, dtype=np.float64) + self.T_world_slot[:3, 3]

    def contains(self, p_world: np.ndarray) -> bool:
        local = self.T_world_slot[:3, :3].T @ (np.asarray(p_world) - self.T_world_slot[:3, 3])
        hx, hy = self.inside_half_xy
        return bool(abs(local[0]) <= hx and abs(local[1]) <= hy and local[2] <= self.inside_max_z)


def _site_pose(site: str) -> tuple[np.ndarray, float]:
    """Site position and its fixture's yaw.

    Every fixture's axis points along world -y: from the WidowX's side of the table towards the
    camera arm's. Seen from a site, the two arms stand about 36 degrees either side of that axis,
    so the WidowX reaches in from one end and the camera arm can look in from the other.
    """
    return np.asarray(_SITES[site], dtype=np.float64), -np.pi / 2


def _place(geoms: list[Geom], xy: np.ndarray, yaw: float) -> tuple[Geom, ...]:
    """Fixture-local geoms (x along the fixture axis) to the world."""
    R = yaw_matrix(yaw)
    out = []
    for g in geoms:
        pos = R @ np.asarray(g.pos) + np.array([xy[0], xy[1], 0.0])
        out.append(Geom(g.kind, g.size, tuple(pos), (g.euler[0], g.euler[1], g.euler[2] + yaw), g.rgba))
    return tuple(out)


def shelf(
    site: str, obj: TaskObject, name: str, clearance: float = 0.06, lift: float | None = None
) -> tuple[Fixture, FixtureSlot]:
    """A low shelf: a board ``clearance`` above the object's top on two side panels, open along its
    axis. The lower the board, the closer to level a view must be to see the object under it; ``lift``
    is how far the object is lifted to slide it in or out (None: the oracle's default)."""
    xy, yaw = _site_pose(site)
    top = obj.height + clearance  # underside of the board
    hx, hy, t = 0.11, 0.12, 0.012
    geoms = [
        Geom("box", (hx, hy + t, 0.0075), (0.0, 0.0, top + 0.0075), rgba=_WOOD),
        Geom("box", (hx, t / 2, top / 2), (0.0, hy + t / 2, top / 2), rgba=_WOOD),
        Geom("box", (hx, t / 2, top / 2), (0.0, -hy - t / 2, top / 2), rgba=_WOOD),
    ]
    slot_x = -0.03  # near the WidowX's opening, so that the wrist stays outside
    R = yaw_matrix(yaw)
    T_slot = make_transform(R, np.array([*xy, 0.0]) + R @ np.array([slot_x, 0.0, 0.0]))
    slot = FixtureSlot("shelf", T_slot, obj.grasp_height + 0.015, (0.08, 0.09), 0.01, lift)
    return Fixture(name, _place(geoms, xy, yaw)), slot


def crate(site: str, obj: TaskObject, name: str) -> tuple[Fixture, FixtureSlot]:
    """A crate whose far and side rims stand 4 cm above the object; a low lip faces the WidowX."""
    xy, yaw = _site_pose(site)
    ix, iy, t = 0.075, _FIXTURE_INNER_HALF_WIDTH, 0.01
    rim = obj.height + _FLOOR + 0.04
    lip = max(0.0, _FLOOR + obj.grasp_height - _GRIPPER_HALF_HEIGHT - 0.01)
    geoms = [
        Geom("box", (ix + t, iy + t, _FLOOR / 2), (0.0, 0.0, _FLOOR / 2), rgba=_CRATE),
        Geom("box", (t / 2, iy + t, rim / 2), (ix + t / 2, 0.0, rim / 2), rgba=_CRATE),
        Geom("box", (ix + t, t / 2, rim / 2), (0.0, iy + t / 2, rim / 2), rgba=_CRATE),
        Geom("box", (ix + t, t / 2, rim / 2), (0.0, -iy - t / 2, rim / 2), rgba=_CRATE),
    ]
    if lip > 0.002:
        geoms.append(Geom("box", (t / 2, iy + t, lip / 2), (-ix - t / 2, 0.0, lip / 2), rgba=_CRATE))
    R = yaw_matrix(yaw)
    T_slot = make_transform(R, np.array([xy[0], xy[1], _FLOOR]))
    slot = FixtureSlot("crate", T_slot, rim + obj.grasp_height + 0.04, (ix, iy), _FLOOR + 0.02)
    return Fixture(name, _place(geoms, xy, yaw)), slot


def drawer(site: str, obj: TaskObject, name: str) -> tuple[Fixture, FixtureSlot]:
    """An open drawer pulled out of a cabinet: the cabinet front hides the far side, the drawer's sides
    the rest of the object's points from level views."""
    xy, yaw = _site_pose(site)
    ix, iy, t = 0.075, _FIXTURE_INNER_HALF_WIDTH, 0.01
    # The sides stand 2 cm above the two lowest query points, hiding at least half of them from level
    # views; the cabinet stands higher still.
    side = np.sort(obj.points[:, 2])[1] + _FLOOR + 0.02
    cabinet = obj.height + 0.04
    lip = max(0.0, _FLOOR + obj.grasp_height - _GRIPPER_HALF_HEIGHT - 0.01)
    geoms = [
        # the cabinet behind the drawer, with a darker drawer front under its top
        Geom("box", (0.09, iy + 0.04, cabinet / 2), (ix + t + 0.09, 0.0, cabinet / 2), rgba=_PANEL),
        Geom("box", (0.004, iy + 0.02, 0.03), (ix + t - 0.003, 0.0, cabinet - 0.05), rgba=_WOOD),
        Geom("box", (ix + t, iy + t, _FLOOR / 2), (0.0, 0.0, _FLOOR / 2), rgba=_WOOD),
        Geom("box", (ix + t, t / 2, side / 2), (0.0, iy + t / 2, side / 2), rgba=_WOOD),
        Geom("box", (ix + t, t / 2, side / 2), (0.0, -iy - t / 2, side / 2), rgba=_WOOD),
    ]
    if lip > 0.002:
        geoms.append(Geom("box", (t / 2, iy + t, lip / 2), (-ix - t / 2, 0.0, lip / 2), rgba=_WOOD))
    R = yaw_matrix(yaw)
    T_slot = make_transform(R, np.array([xy[0], xy[1], _FLOOR]))
    slot = FixtureSlot("drawer", T_slot, cabinet + obj.grasp_height + 0.03, (ix, iy), _FLOOR + 0.02)
    return Fixture(name, _place(geoms, xy, yaw)), slot


_FIXTURES = {"shelf": shelf, "crate": crate, "drawer": drawer}


def _spray() -> TaskObject:
    blue, white, black = (0.15, 0.4, 0.85, 1.0), (0.95, 0.95, 0.95, 1.0), (0.1, 0.1, 0.12, 1.0)
    geoms = (
        Geom("cylinder", (0.028, 0.06), (0.0, 0.0, 0.06), rgba=blue),
        Geom("cylinder", (0.014, 0.0075), (0.0, 0.0, 0.1275), rgba=white),
        Geom("box", (0.022, 0.012, 0.01), (0.004, 0.0, 0.145), rgba=white),
        Geom("box", (0.008, 0.004, 0.004), (0.03, 0.0, 0.148), rgba=black),
    )
    # the head's top (front and back) and the bottle's shoulder either side of the cap
    points = np.array(
        [[0.013, 0.0, 0.1565], [-0.012, 0.0, 0.1565], [0.0, 0.022, 0.1215], [0.0, -0.022, 0.1215]]
    )
    return TaskObject(ObjectModel("spray", geoms, 0.15), 0.155, 0.07, 0.056, points, round=True)


def _doll() -> TaskObject:
    skin, dress, hair = (0.95, 0.78, 0.65, 1.0), (0.85, 0.25, 0.45, 1.0), (0.45, 0.28, 0.12, 1.0)
    geoms = (
        Geom("box", (0.02, 0.028, 0.038), (0.0, 0.0, 0.038), rgba=dress),
        Geom("sphere", (0.027,), (0.0, 0.0, 0.1), rgba=skin),
        Geom("sphere", (0.02,), (-0.012, 0.0, 0.108), rgba=hair),
        Geom("capsule", (0.008, 0.02), (0.006, 0.036, 0.05), (0.3, 0.0, 0.0), rgba=skin),
        Geom("capsule", (0.008, 0.02), (0.006, -0.036, 0.05), (-0.3, 0.0, 0.0), rgba=skin),
    )
    # the top of the head, an ear and both hands: seen from the front as from behind
    points = np.array(
        [[0.004, 0.0, 0.1285], [0.0, -0.0285, 0.1], [0.006, 0.03, 0.0775], [0.006, -0.03, 0.0775]]
    )
    return TaskObject(ObjectModel("doll", geoms, 0.08), 0.127, 0.04, 0.056, points)


def _toilet_paper() -> TaskObject:
    white, core = (0.97, 0.97, 0.95, 1.0), (0.55, 0.45, 0.35, 1.0)
    geoms = (
        Geom("cylinder", (0.034, 0.05), (0.0, 0.0, 0.05), rgba=white),
        Geom("cylinder", (0.013, 0.0008), (0.0, 0.0, 0.1005), rgba=core),
    )
    points = np.array(
        [[0.026, 0.0, 0.1015], [0.0, 0.026, 0.1015], [0.0, -0.026, 0.1015], [-0.026, 0.0, 0.1015]]
    )
    return TaskObject(ObjectModel("toilet_paper", geoms, 0.1), 0.1, 0.05, 0.068, points, round=True)


def _towel() -> TaskObject:
    red, stripe = (0.8, 0.2, 0.15, 1.0), (0.95, 0.9, 0.8, 1.0)
    geoms = (
        Geom("box", (0.06, 0.0325, 0.03), (0.0, 0.0, 0.03), rgba=red),
        Geom("box", (0.061, 0.008, 0.0008), (0.0, 0.0, 0.0605), rgba=stripe),
    )
    points = np.array(
        [[0.05, 0.024, 0.0615], [0.05, -0.024, 0.0615], [-0.05, 0.024, 0.0615], [-0.05, -0.024, 0.0615]]
    )
    # Held 3 cm behind its centre: the gripper's fingers reach 3.5 cm back from the tool point.
    return TaskObject(
        ObjectModel("towel", geoms, 0.12, friction=1.2), 0.06, 0.035, 0.065, points, grasp_x=-0.03
    )


# Per task: description, object, start and goal fixture as (kind, site) or (kind, site, keyword
# arguments of the fixture builder); fixtures without arguments keep the builders' defaults.
#
# Why spray and towel have a lower shelf board: with the camera arm behind the WidowX (where the
# demonstrator stood) both arms look into every fixture from the same side, and the goal crate's or
# drawer's low lip faces that side. Under a board 6 cm over the object, 3 of its 4 points stayed
# visible, even while the gripper lifts it 1.5 cm to slide it out, from views up to about 33 (spray)
# or 18 (towel) degrees below level, straight on; so one view above and beside the WidowX's shoulder
# saw the object under the shelf, on the way and in the goal, and the best fixed camera succeeded on
# 86 % (spray) and 92 % (towel) of 50 seeds. A board 3 cm over the spray (4 cm over the towel)
# leaves about 11 (10) degrees for the lifted object, and no fixed view keeps 3 of 4 points from
# there through the carry into the goal (on 5 calibration seeds). The towel's board is the lowest
# that leaves the oracle's camera a view of every step (3 cm left a step or two unseen on 4 of 6
# seeds). The doll's and the toilet paper's fixtures are unchanged: no fixed view kept those tasks
# visible.
_TASKS = {
    "spray": (
        "put the spray bottle from the shelf into the crate",
        _spray,
        ("shelf", "left", {"clearance": 0.03}),
        ("crate", "right"),
    ),
    "doll": (
        "take the doll out of the drawer and put it under the shelf",
        _doll,
        ("drawer", "right"),
        ("shelf", "left"),
    ),
    "toilet_paper": (
        "move the toilet paper roll from the crate to the shelf",
        _toilet_paper,
        ("crate", "left"),
        ("shelf", "right"),
    ),
    "towel": (
        "put the towel from the shelf into the drawer",
        _towel,
        ("shelf", "far_right", {"clearance": 0.04, "lift": 0.005}),
        ("drawer", "left"),
    ),
}


def _build_fixture(spec: tuple, obj: TaskObject, role: str) -> tuple[Fixture, FixtureSlot]:
    """The fixture of a ``_TASKS`` spec ``(kind, site[, kwargs])``, named ``<role>_<kind>``."""
    kind, site, *kwargs = spec
    return _FIXTURES[kind](site, obj, f"{role}_{kind}", **(kwargs[0] if kwargs else {}))


# Where the Z1 stands, per task, when not at its config's default (marker frame, metres). A camera
# behind the WidowX sees into a shelf past the arm only from the side away from it: the doll's goal
# shelf is on the left, so its camera arm stands to the right (measured: oracle success on 3 seeds
# 1/3 at the default, 3/3 here; the other tasks succeed from the default).
# The towel's start shelf is at the far right: with the camera arm at the default, the views that see
# under its board at the grasp put the Z1 against the WidowX AI stretched into the shelf, so the Z1
# stands to the left (with the towel lifted 5 mm, not 15, to slide it out: the lifted towel stays
# under a view the Z1 can follow; oracle success on seeds 1000-1001, 0/2 before).
_Z1_BASE_XYZ = {"doll": (0.30, -0.75, -0.20), "towel": (-0.12, -0.75, -0.20)}


@dataclass(frozen=True)
class TaskConfig:
    start_jitter_xy: float = 0.02  # half range of the uniform start position offset, metres (fixture frame)
    start_jitter_yaw: float = 0.35  # half range of the start yaw offset, radians
    goal_tolerance_xy: float = 0.05  # object base within this distance of the goal slot, metres
    goal_tolerance_tilt: float = np.deg2rad(25.0)  # object tilt from upright, radians
    n_goal_points: int = 2  # query points on the goal (floor of the goal slot)


class Task:
    """One task: fixtures, object, randomised start, query points and the success test."""

    def __init__(self, name: str, config: TaskConfig | None = None):
        if name not in _TASKS:
            raise ValueError(f"unknown task {name!r}; tasks are {list(TASK_NAMES)}")
        self.name = name
        self.config = config or TaskConfig()
        description, make_object, start_spec, goal_spec = _TASKS[name]
        self.description = description
        self.object = make_object()
        start_fixture, self.start_slot = _build_fixture(start_spec, self.object, "start")
        goal_fixture, self.goal_slot = _build_fixture(goal_spec, self.object, "goal")
        self.fixtures = (start_fixture, goal_fixture)
        self.T_marker_z1_base = Z1_D435.T_marker_base  # the camera arm's base (calibration, marker frame)
        if name in _Z1_BASE_XYZ:
            self.T_marker_z1_base = make_transform(
                self.T_marker_z1_base[:3, :3], np.asarray(_Z1_BASE_XYZ[name])
            )
        # On the goal floor either side of where the object will stand.
        half = 0.06 if self.goal_slot.kind == "shelf" else 0.055
        x = 0.03 if self.goal_slot.kind == "shelf" else 0.02
        ys = np.linspace(-half, half, self.config.n_goal_points) if self.config.n_goal_points > 1 else [half]
        goal_local = np.array([[x, y, 0.0015] for y in ys])
        self.goal_points_world = np.array([self.goal_slot.local_to_world(p) for p in goal_local])

    @property
    def n_object_points(self) -> int:
        return len(self.object.points)

    @property
    def n_points(self) -> int:
        return self.n_object_points + len(self.goal_points_world)

    def sample_start(self, rng: np.random.Generator) -> np.ndarray:
        """Random initial object pose ``T_world_obj`` in the start fixture."""
        cfg = self.config
        dx, dy = rng.uniform(-cfg.start_jitter_xy, cfg.start_jitter_xy, size=2)
        dyaw = rng.uniform(-cfg.start_jitter_yaw, cfg.start_jitter_yaw)
        slot = self.start_slot.T_world_slot
        p = slot[:3, 3] + slot[:3, :3] @ np.array([dx, dy, 0.0])
        return make_transform(yaw_matrix(self.start_slot.yaw + dyaw), p)

    def points_world(self, T_world_obj: np.ndarray) -> np.ndarray:
        """All ``N`` query points in the world: the object's (moving) then the goal's (fixed)."""
        obj = self.object.points @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]
        return np.concatenate([obj, self.goal_points_world], axis=0)

    def object_at_goal(self, T_world_obj: np.ndarray) -> bool:
        """Object pose at the goal within tolerance: upright, inside the goal fixture, near the slot."""
        cfg = self.config
        slot = self.goal_slot
        tilt = float(np.arccos(np.clip(T_world_obj[2, 2], -1.0, 1.0)))  # angle between object z and up
        near = np.linalg.norm(T_world_obj[:2, 3] - slot.T_world_slot[:2, 3]) <= cfg.goal_tolerance_xy
        return bool(near and tilt <= cfg.goal_tolerance_tilt and slot.contains(T_world_obj[:3, 3]))

    def object_lifted(self, T_world_obj: np.ndarray, T_world_obj_start: np.ndarray) -> bool:
        return bool(T_world_obj[2, 3] > T_world_obj_start[2, 3] + 0.01)


def tool_pose_for_grasp(T_world_obj: np.ndarray, obj: TaskObject, approach_yaw: float) -> np.ndarray:
    """The WidowX tool pose that holds ``obj`` (at ``T_world_obj``) from the side along ``approach_yaw``."""
    p = T_world_obj[:3, :3] @ obj.grasp_point + T_world_obj[:3, 3]
    return make_transform(yaw_matrix(approach_yaw), p)

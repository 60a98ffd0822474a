"""A URDF of a vendor's MJCF arm, for the URDF-based kinematics (pytorch-kinematics, the URDF parser).

The WidowX AI is published as MJCF (``trossen_arm_sim``'s ``wxai_follower.xml``). Its tree is plain:
bodies with a position (and optional quaternion), at most one hinge or slide joint each at the body
origin, mesh / box visual geoms, sites. That maps one to one onto URDF links and joints; each site
becomes a fixed child link so that it can be an FK / IK target. Only what the kinematics reads is
written: joint origins, axes and limits, and the visual geometry (meshes by absolute path, boxes).
MJCF features outside that subset (joints off the body origin, several joints per body, ``euler`` or
``axisangle`` orientations, a ``meshdir``) are refused with the file and element named, not
approximated.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


def _floats(text: str | None, n: int, default: tuple[float, ...]) -> np.ndarray:
    if text is None:
        return np.asarray(default, dtype=np.float64)
    values = np.array([float(v) for v in text.split()], dtype=np.float64)
    if len(values) != n:
        raise ValueError(f"expected {n} numbers, got {text!r}")
    return values


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in values)


def _rpy(element: ET.Element, path: Path) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed x-y-z) of an element's MJCF ``quat`` (w x y z)."""
    for unsupported in ("euler", "axisangle", "xyaxes", "zaxis"):
        if element.get(unsupported) is not None:
            raise ValueError(f"{path}: <{element.tag} name={element.get('name')!r}> uses {unsupported}=")
    w, x, y, z = _floats(element.get("quat"), 4, (1.0, 0.0, 0.0, 0.0))
    return Rotation.from_quat([x, y, z, w]).as_euler("xyz")


def _geom_defaults(root: ET.Element) -> dict[str, dict[str, str]]:
    """Geom attributes of each ``<default class>`` (nested classes inherit their parent's)."""
    out: dict[str, dict[str, str]] = {}

    def walk(element: ET.Element, inherited: dict[str, str]) -> None:
        for child in element.findall("default"):
            attrs = dict(inherited)
            geom = child.find("geom")
            if geom is not None:
                attrs.update(geom.attrib)
            out[child.get("class", "main")] = attrs
            walk(child, attrs)

    for default in root.findall("default"):
        attrs = dict(default.find("geom").attrib) if default.find("geom") is not None else {}
        out["main"] = attrs
        walk(default, attrs)
    return out


def urdf_from_mjcf(path: Path, velocity_limits: dict[str, float], effort_limit: float = 0.0) -> str:
    """The URDF text of the MJCF arm at ``path``; ``velocity_limits`` per joint name (MJCF has none)."""
    path = Path(path)
    try:
        root = ET.fromstring(path.read_text())
    except ET.ParseError as err:
        raise ValueError(f"{path}: not valid XML ({err})") from err
    compiler = root.find("compiler")
    if compiler is not None and compiler.get("angle", "degree") != "radian":
        raise ValueError(f"{path}: <compiler angle=...> must be radian")
    if compiler is not None and compiler.get("meshdir") is not None:
        raise ValueError(f"{path}: <compiler meshdir=...> is not supported")
    meshes = {
        m.get("name"): (path.parent / m.get("file"), _floats(m.get("scale"), 3, (1.0, 1.0, 1.0)))
        for m in root.iter("mesh")
        if m.get("file")
    }
    defaults = _geom_defaults(root)
    worldbody = root.find("worldbody")
    bodies = worldbody.findall("body") if worldbody is not None else []
    if len(bodies) != 1:
        raise ValueError(f"{path}: <worldbody> must hold exactly one root body, found {len(bodies)}")

    robot = ET.Element("robot", name=root.get("model", path.stem))

    def add_visuals(link: ET.Element, body: ET.Element) -> None:
        for geom in body.findall("geom"):
            attrs = {**defaults.get("main", {}), **defaults.get(geom.get("class", "main"), {}), **geom.attrib}
            # MJCF visual geoms do not collide (contype = conaffinity = 0); the rest are collision shapes.
            if attrs.get("contype", "1") != "0" or attrs.get("conaffinity", "1") != "0":
                continue
            visual = ET.SubElement(link, "visual")
            pos = _floats(attrs.get("pos"), 3, (0.0, 0.0, 0.0))
            ET.SubElement(visual, "origin", xyz=_fmt(pos), rpy=_fmt(_rpy(geom, path)))
            geometry = ET.SubElement(visual, "geometry")
            kind = attrs.get("type", "sphere")
            if kind == "mesh":
                mesh_file, scale = meshes[attrs["mesh"]]
                ET.SubElement(geometry, "mesh", filename=str(mesh_file), scale=_fmt(scale))
            elif kind == "box":
                ET.SubElement(geometry, "box", size=_fmt(2 * _floats(attrs.get("size"), 3, (0, 0, 0))))
            else:
                raise ValueError(f"{path}: visual geom of type {kind!r} in body {body.get('name')!r}")

    def add_body(body: ET.Element, parent: str | None) -> None:
        name = body.get("name")
        link = ET.SubElement(robot, "link", name=name)
        add_visuals(link, body)
        if parent is not None:
            joints = body.findall("joint")
            if len(joints) > 1:
                raise ValueError(f"{path}: body {name!r} has {len(joints)} joints; one at most is supported")
            xml_joint = joints[0] if joints else None
            if xml_joint is None:
                joint = ET.SubElement(robot, "joint", name=f"{parent}_to_{name}", type="fixed")
            else:
                kind = xml_joint.get("type", "hinge")
                if kind not in ("hinge", "slide"):
                    raise ValueError(f"{path}: joint {xml_joint.get('name')!r} of type {kind!r}")
                if np.any(_floats(xml_joint.get("pos"), 3, (0.0, 0.0, 0.0)) != 0):
                    raise ValueError(f"{path}: joint {xml_joint.get('name')!r} is off its body's origin")
                joint_name = xml_joint.get("name")
                joint_type = "revolute" if kind == "hinge" else "prismatic"
                joint = ET.SubElement(robot, "joint", name=joint_name, type=joint_type)
            ET.SubElement(joint, "parent", link=parent)
            ET.SubElement(joint, "child", link=name)
            pos = _floats(body.get("pos"), 3, (0.0, 0.0, 0.0))
            ET.SubElement(joint, "origin", xyz=_fmt(pos), rpy=_fmt(_rpy(body, path)))
            if xml_joint is not None:
                axis = _floats(xml_joint.get("axis"), 3, (0.0, 0.0, 1.0))
                ET.SubElement(joint, "axis", xyz=_fmt(axis / np.linalg.norm(axis)))
                if xml_joint.get("range") is None:
                    raise ValueError(f"{path}: joint {joint_name!r} has no range")
                if joint_name not in velocity_limits:
                    raise ValueError(f"{path}: no velocity limit given for joint {joint_name!r}")
                lower, upper = _floats(xml_joint.get("range"), 2, (0.0, 0.0))
                ET.SubElement(
                    joint,
                    "limit",
                    lower=_fmt([lower]),
                    upper=_fmt([upper]),
                    velocity=_fmt([velocity_limits[joint_name]]),
                    effort=_fmt([effort_limit]),
                )
        for site in body.findall("site"):
            site_name = site.get("name")
            ET.SubElement(robot, "link", name=site_name)
            joint = ET.SubElement(robot, "joint", name=f"{name}_to_{site_name}", type="fixed")
            ET.SubElement(joint, "parent", link=name)
            ET.SubElement(joint, "child", link=site_name)
            pos = _floats(site.get("pos"), 3, (0.0, 0.0, 0.0))
            ET.SubElement(joint, "origin", xyz=_fmt(pos), rpy=_fmt(_rpy(site, path)))
        for child in body.findall("body"):
            add_body(child, name)

    if np.any(_floats(bodies[0].get("pos"), 3, (0.0, 0.0, 0.0)) != 0) or np.any(_rpy(bodies[0], path) != 0):
        raise ValueError(f"{path}: the root body {bodies[0].get('name')!r} must sit at the origin, unrotated")
    add_body(bodies[0], None)
    return ET.tostring(robot, encoding="unicode")

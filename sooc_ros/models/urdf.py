"""URDF for the models' optional ``urdf`` hook: a small builder (links with a visual and an
inertial, joints) and the movable joints of a URDF. models.description loads a model's task
file, calls its hook and checks what it returned."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Optional, Sequence

__all__ = ["Robot", "movable_joints"]

COLOURS = {"link": (0.35, 0.45, 0.65, 1.0), "joint": (0.2, 0.2, 0.2, 1.0), "mass": (0.75, 0.45, 0.2, 1.0)}


def _xyz(v: Sequence[float]) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


class Robot:
    """A URDF under construction: ``link`` and ``joint`` add elements, ``text`` is the document."""

    def __init__(self, name: str) -> None:
        self.root = ET.Element("robot", name=name)
        for colour, rgba in COLOURS.items():
            ET.SubElement(ET.SubElement(self.root, "material", name=colour), "color", rgba=_xyz(rgba))

    def link(self, name: str, shape: Optional[tuple] = None, origin=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0),
             colour: str = "link", mass: float = 0.0, com=(0.0, 0.0, 0.0), izz: float = 0.0) -> None:
        """shape: ("cylinder", radius, length), ("sphere", radius) or ("box", x, y, z), drawn at
        origin/rpy in the link's frame; mass > 0: an inertial at com, ixx = iyy = izz about it
        (a cube's, a point's)."""
        el = ET.SubElement(self.root, "link", name=name)
        if shape is not None:
            vis = ET.SubElement(el, "visual")
            ET.SubElement(vis, "origin", xyz=_xyz(origin), rpy=_xyz(rpy))
            geo = ET.SubElement(vis, "geometry")
            kind, *size = shape
            if kind == "cylinder":
                ET.SubElement(geo, "cylinder", radius=f"{size[0]:.9g}", length=f"{size[1]:.9g}")
            elif kind == "sphere":
                ET.SubElement(geo, "sphere", radius=f"{size[0]:.9g}")
            else:
                ET.SubElement(geo, "box", size=_xyz(size))
            ET.SubElement(vis, "material", name=colour)
        if mass > 0:
            inertial = ET.SubElement(el, "inertial")
            ET.SubElement(inertial, "origin", xyz=_xyz(com), rpy="0 0 0")
            ET.SubElement(inertial, "mass", value=f"{mass:.9g}")
            i = f"{max(izz, 1e-12):.9g}"
            ET.SubElement(inertial, "inertia", ixx=i, ixy="0", ixz="0", iyy=i, iyz="0", izz=i)

    def joint(self, name: str, kind: str, parent: str, child: str, xyz=(0.0, 0.0, 0.0),
              axis=(0.0, 0.0, 1.0), limits: Optional[tuple] = None) -> None:
        """kind: revolute, prismatic, continuous or fixed; limits (lower, upper, effort,
        velocity) for revolute and prismatic joints."""
        el = ET.SubElement(self.root, "joint", name=name, type=kind)
        ET.SubElement(el, "parent", link=parent)
        ET.SubElement(el, "child", link=child)
        ET.SubElement(el, "origin", xyz=_xyz(xyz), rpy="0 0 0")
        if kind != "fixed":
            ET.SubElement(el, "axis", xyz=_xyz(axis))
        if kind in ("revolute", "prismatic"):
            lo, hi, effort, velocity = limits if limits is not None else (-3.14159265, 3.14159265, 0.0, 0.0)
            ET.SubElement(el, "limit", lower=f"{lo:.9g}", upper=f"{hi:.9g}", effort=f"{effort:.9g}",
                          velocity=f"{velocity:.9g}")

    def text(self) -> str:
        ET.indent(self.root)
        return '<?xml version="1.0"?>\n' + ET.tostring(self.root, encoding="unicode") + "\n"


def movable_joints(urdf: str) -> list:
    """The names of a URDF's non-fixed joints, in document order (ValueError if it is not a URDF)."""
    try:
        root = ET.fromstring(urdf)
    except ET.ParseError as exc:
        raise ValueError(f"not XML: {exc}") from None
    if root.tag != "robot":
        raise ValueError(f"a URDF's root element is <robot>, got <{root.tag}>")
    return [j.get("name") for j in root.iter("joint") if j.get("type") != "fixed"]

"""A small URDF writer for procedural articulated objects.

Only what the procedural generators need: links made of boxes, cylinders and
spheres (each used for both the visual and the collision, so the collision
geometry is a set of convex parts), and fixed / revolute / prismatic joints.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


@dataclass
class Shape:
    """One convex part of a link: ``kind`` is ``box``, ``cylinder`` or ``sphere``."""

    kind: str
    size: tuple[float, ...]
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    name: str | None = None

    def geometry_element(self) -> ET.Element:
        geom = ET.Element("geometry")
        if self.kind == "box":
            ET.SubElement(geom, "box", size=_fmt(self.size))
        elif self.kind == "cylinder":
            radius, length = self.size
            ET.SubElement(geom, "cylinder", radius=f"{radius:.6g}", length=f"{length:.6g}")
        elif self.kind == "sphere":
            ET.SubElement(geom, "sphere", radius=f"{self.size[0]:.6g}")
        else:
            raise ValueError(f"unknown shape kind {self.kind!r}")
        return geom


@dataclass
class Link:
    name: str
    shapes: list[Shape] = field(default_factory=list)

    def box(self, size: Vec3, xyz: Vec3, rgba, *, name: str | None = None):
        self.shapes.append(Shape("box", tuple(size), tuple(xyz), (0, 0, 0), tuple(rgba), name))
        return self

    def cylinder(self, radius: float, length: float, xyz: Vec3, rgba, *, rpy: Vec3 = (0, 0, 0),
                 name: str | None = None):
        self.shapes.append(Shape("cylinder", (radius, length), tuple(xyz), tuple(rpy), tuple(rgba), name))
        return self

    def sphere(self, radius: float, xyz: Vec3, rgba, *, name: str | None = None):
        self.shapes.append(Shape("sphere", (radius,), tuple(xyz), (0, 0, 0), tuple(rgba), name))
        return self


@dataclass
class Joint:
    name: str
    type: str
    parent: str
    child: str
    xyz: Vec3
    axis: Vec3 = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0


@dataclass
class URDF:
    """An in-memory URDF document.

    Examples:
        >>> doc = URDF("box_on_slider")
        >>> base = doc.link("base").box((0.1, 0.1, 0.1), (0, 0, 0.05), (1, 0, 0, 1))
        >>> _ = doc.link("slider").box((0.02, 0.1, 0.02), (0, 0, 0), (0, 1, 0, 1))
        >>> doc.joint("j0", "prismatic", "base", "slider", (0, 0, 0.1), axis=(1, 0, 0), lower=0, upper=0.1)
        >>> "<joint" in doc.to_xml()
        True
    """

    name: str
    links: list[Link] = field(default_factory=list)
    joints: list[Joint] = field(default_factory=list)

    def link(self, name: str) -> Link:
        if any(link.name == name for link in self.links):
            raise ValueError(f"duplicate link name {name!r}")
        link = Link(name)
        self.links.append(link)
        return link

    def joint(self, name: str, type: str, parent: str, child: str, xyz: Vec3, *,
              axis: Vec3 = (0.0, 0.0, 1.0), lower: float = 0.0, upper: float = 0.0) -> None:
        if type not in ("fixed", "revolute", "prismatic"):
            raise ValueError(f"unsupported joint type {type!r}")
        self.joints.append(Joint(name, type, parent, child, tuple(xyz), tuple(axis), lower, upper))

    def to_xml(self) -> str:
        robot = ET.Element("robot", name=self.name)
        for link in self.links:
            el = ET.SubElement(robot, "link", name=link.name)
            for i, shape in enumerate(link.shapes):
                label = shape.name or f"{link.name}_part{i}"
                vis = ET.SubElement(el, "visual", name=label)
                ET.SubElement(vis, "origin", xyz=_fmt(shape.xyz), rpy=_fmt(shape.rpy))
                vis.append(shape.geometry_element())
                mat = ET.SubElement(vis, "material", name=f"{label}_mat")
                ET.SubElement(mat, "color", rgba=_fmt(shape.rgba))
                col = ET.SubElement(el, "collision", name=label)
                ET.SubElement(col, "origin", xyz=_fmt(shape.xyz), rpy=_fmt(shape.rpy))
                col.append(shape.geometry_element())
        for joint in self.joints:
            el = ET.SubElement(robot, "joint", name=joint.name, type=joint.type)
            ET.SubElement(el, "origin", xyz=_fmt(joint.xyz), rpy="0 0 0")
            ET.SubElement(el, "parent", link=joint.parent)
            ET.SubElement(el, "child", link=joint.child)
            if joint.type != "fixed":
                ET.SubElement(el, "axis", xyz=_fmt(joint.axis))
                ET.SubElement(el, "limit", lower=f"{joint.lower:.6g}", upper=f"{joint.upper:.6g}",
                              effort="100", velocity="2")
        ET.indent(robot)
        return ET.tostring(robot, encoding="unicode")

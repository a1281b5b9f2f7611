"""Loader for articulated objects in the PartNet-Mobility folder format.

A folder holds ``mobility.urdf`` (meshes under it, usually ``textured_objs/``),
``meta.json`` (``model_cat``, optionally ``scale``) and ``semantics.txt``
(``<link> <joint kind> <label>`` per line). The loader validates the asset,
finds its movable joints and their semantics, chooses a realistic scale, and
computes the object's kinematics (link poses and bounds at any joint
configuration) without a simulator, so the task can place the object in reach.

Every problem raises :class:`ObjectAssetError`, whose message names the file
and the problem.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Typical largest dimension (metres) per PartNet-Mobility category, used to
#: scale an asset whose ``meta.json`` gives no ``scale`` (the dataset is
#: normalised to unit size).
TYPICAL_SIZE = {
    "Faucet": 0.35,
    "Table": 1.0,
    "StorageFurniture": 0.8,
    "Door": 1.3,
    "Refrigerator": 1.2,
    "Switch": 0.15,
}

MOVABLE_TYPES = ("revolute", "prismatic", "continuous")


class ObjectAssetError(ValueError):
    """An articulated-object asset is missing, malformed or unusable."""


@dataclass(frozen=True)
class JointInfo:
    """A movable joint of an object (limits already scaled; radians or metres)."""

    name: str
    type: str  # "revolute" or "prismatic" ("continuous" joints are revolute over [-pi, pi])
    lower: float
    upper: float
    parent: str
    child: str
    axis: tuple[float, float, float]
    semantic: str = ""

    @property
    def range(self) -> float:
        return self.upper - self.lower

    @property
    def middle(self) -> float:
        return 0.5 * (self.lower + self.upper)


@dataclass
class _Geom:
    kind: str
    size: tuple[float, ...]
    origin: np.ndarray  # 4x4, link frame
    mesh: Path | None = None
    mesh_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class _JointDef:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float = 0.0
    upper: float = 0.0


@dataclass
class ArticulatedObjectAsset:
    """A validated articulated object, ready to be loaded into a ManiSkill scene.

    Attributes:
        name: model id (folder name).
        category: PartNet-Mobility ``model_cat`` (``"StorageFurniture"``, ...).
        root: the folder.
        urdf_path: path of ``mobility.urdf``.
        scale: the factor applied to the URDF's geometry.
        joints: the movable joints, in URDF order.
        handles: grasp points of handles (procedural objects only), for scripted
            validation; ``{"link", "joint", "grasp" (link frame, scaled), "approach"}``.
        source: ``"actaim2-procedural"`` or ``"partnet-mobility"``.
    """

    name: str
    category: str
    root: Path
    urdf_path: Path
    scale: float
    joints: tuple[JointInfo, ...]
    handles: tuple[dict, ...] = ()
    source: str = "partnet-mobility"
    meta: dict = field(default_factory=dict, repr=False)
    _links: list[str] = field(default_factory=list, repr=False)
    _geoms: dict[str, list[_Geom]] = field(default_factory=dict, repr=False)
    _joint_defs: list[_JointDef] = field(default_factory=list, repr=False)

    # --- kinematics ---------------------------------------------------------------------
    def middle_qpos(self) -> dict[str, float]:
        """Each movable joint at the middle of its range (the task's initial state)."""
        return {j.name: j.middle for j in self.joints}

    def link_poses(self, qpos: dict[str, float] | None = None) -> dict[str, np.ndarray]:
        """4x4 pose of every link in the object frame (scaled), at ``qpos`` (default: all zero)."""
        qpos = qpos or {}
        children = {j.child for j in self._joint_defs}
        roots = [name for name in self._links if name not in children]
        poses = {name: np.eye(4) for name in roots}
        pending = list(self._joint_defs)
        while pending:
            progressed = False
            for jd in list(pending):
                if jd.parent not in poses:
                    continue
                q = float(qpos.get(jd.name, 0.0))
                motion = np.eye(4)
                if jd.type in ("revolute", "continuous"):
                    motion[:3, :3] = _axis_angle(jd.axis, q)
                elif jd.type == "prismatic":
                    motion[:3, 3] = jd.axis * q / self.scale
                poses[jd.child] = poses[jd.parent] @ jd.origin @ motion
                pending.remove(jd)
                progressed = True
            if not progressed:
                raise ObjectAssetError(f"{self.urdf_path}: joints do not form a tree")
        for pose in poses.values():
            pose[:3, 3] *= self.scale
        return poses

    def link_bounds(self, qpos: dict[str, float] | None = None) -> dict[str, np.ndarray]:
        """Axis-aligned bounds ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` of each link's collision geometry."""
        poses = self.link_poses(qpos)
        out = {}
        for link, geoms in self._geoms.items():
            pts = [_geom_corners(g) for g in geoms]
            if not pts:
                continue
            local = np.concatenate(pts, 0) * self.scale
            world = local @ poses[link][:3, :3].T + poses[link][:3, 3]
            out[link] = np.stack([world.min(0), world.max(0)])
        return out

    def bounds(self, qpos: dict[str, float] | None = None) -> np.ndarray:
        """Bounds of the whole object at ``qpos`` (default: every joint at zero)."""
        b = np.stack(list(self.link_bounds(qpos).values()))
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    c, s, C = math.cos(angle), math.sin(angle), 1 - math.cos(angle)
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    return _axis_angle(np.array([0, 0, 1.0]), y) @ _axis_angle(np.array([0, 1.0, 0]), p) @ \
        _axis_angle(np.array([1.0, 0, 0]), r)


def _geom_corners(g: _Geom) -> np.ndarray:
    if g.kind == "box":
        h = np.asarray(g.size) / 2
    elif g.kind == "cylinder":
        r, length = g.size
        h = np.array([r, r, length / 2])
    elif g.kind == "sphere":
        h = np.array([g.size[0]] * 3)
    else:  # mesh
        pts = _mesh_vertices(g.mesh) * np.asarray(g.mesh_scale)
        return pts @ g.origin[:3, :3].T + g.origin[:3, 3]
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    return corners @ g.origin[:3, :3].T + g.origin[:3, 3]


_MESH_CACHE: dict[Path, np.ndarray] = {}


def _mesh_vertices(path: Path) -> np.ndarray:
    if path not in _MESH_CACHE:
        if path.suffix.lower() == ".obj":  # fast path: read the vertex lines only
            verts = [line.split()[1:4] for line in path.read_text(errors="replace").splitlines()
                     if line.startswith("v ")]
            arr = np.asarray(verts, dtype=float) if verts else np.zeros((0, 3))
        else:
            import trimesh

            mesh = trimesh.load(path, force="mesh")
            arr = np.asarray(mesh.vertices, dtype=float)
        if len(arr) == 0:
            raise ObjectAssetError(f"{path}: mesh has no vertices")
        _MESH_CACHE[path] = arr
    return _MESH_CACHE[path]


def _floats(text: str | None, n: int, what: str, where: Path) -> np.ndarray:
    if text is None:
        return np.zeros(n)
    try:
        vals = np.array([float(v) for v in text.split()])
    except ValueError as e:
        raise ObjectAssetError(f"{where}: {what} {text!r} is not numeric") from e
    if vals.shape != (n,) or not np.all(np.isfinite(vals)):
        raise ObjectAssetError(f"{where}: {what} {text!r} must be {n} finite numbers")
    return vals


def _origin(el: ET.Element | None, where: Path) -> np.ndarray:
    T = np.eye(4)
    if el is None:
        return T
    T[:3, 3] = _floats(el.get("xyz"), 3, "origin xyz", where)
    T[:3, :3] = _rpy_matrix(*_floats(el.get("rpy"), 3, "origin rpy", where))
    return T


def _parse_geometry(el: ET.Element, urdf: Path, link: str) -> _Geom:
    origin = _origin(el.find("origin"), urdf)
    geom = el.find("geometry")
    if geom is None or len(geom) == 0:
        raise ObjectAssetError(f"{urdf}: link {link!r} has a {el.tag} without geometry")
    shape = geom[0]
    try:
        if shape.tag == "box":
            return _Geom("box", tuple(_floats(shape.get("size"), 3, "box size", urdf)), origin)
        if shape.tag == "cylinder":
            return _Geom("cylinder", (float(shape.get("radius")), float(shape.get("length"))), origin)
        if shape.tag == "sphere":
            return _Geom("sphere", (float(shape.get("radius")),), origin)
    except (TypeError, ValueError) as e:
        raise ObjectAssetError(f"{urdf}: link {link!r}: bad {shape.tag} dimensions") from e
    if shape.tag == "mesh":
        filename = shape.get("filename")
        if not filename:
            raise ObjectAssetError(f"{urdf}: link {link!r} has a mesh without a filename")
        filename = filename.removeprefix("package://")
        path = (urdf.parent / filename).resolve()
        if not path.is_file():
            raise ObjectAssetError(f"{urdf}: link {link!r} references missing mesh file {path}")
        scale = tuple(_floats(shape.get("scale"), 3, "mesh scale", urdf)) if shape.get("scale") else (1.0, 1.0, 1.0)
        return _Geom("mesh", (), origin, path, scale)
    raise ObjectAssetError(f"{urdf}: link {link!r} has unsupported geometry <{shape.tag}>")


def _read_semantics(path: Path) -> dict[str, str]:
    out = {}
    if not path.exists():
        return out
    for n, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 3:
            raise ObjectAssetError(f"{path}:{n}: expected '<link> <joint kind> <label>', got {line!r}")
        out[parts[0]] = parts[2]
    return out


def load_partnet_mobility(folder: str | Path, *, scale: float | None = None) -> ArticulatedObjectAsset:
    """Load and validate one PartNet-Mobility style folder.

    Args:
        folder: the folder that holds ``mobility.urdf``.
        scale: factor applied to the geometry. By default, ``meta.json``'s
            ``scale``, else one that gives the category's typical size
            (:data:`TYPICAL_SIZE`), else 1.

    Raises:
        ObjectAssetError: missing or malformed URDF, missing mesh file, no movable
            joint, inverted or non-numeric joint limits. The message names the file.

    Examples:
        >>> from actaim2.envs.objects import load_partnet_mobility
        >>> asset = load_partnet_mobility("path/to/partnet-mobility/45135")  # doctest: +SKIP
        >>> [(j.name, j.type, j.semantic) for j in asset.joints]  # doctest: +SKIP
    """
    root = Path(folder)
    urdf = root / "mobility.urdf"
    if not urdf.is_file():
        raise ObjectAssetError(f"{urdf}: no such file (a PartNet-Mobility folder holds mobility.urdf)")
    try:
        tree = ET.parse(urdf)
    except ET.ParseError as e:
        raise ObjectAssetError(f"{urdf}: malformed URDF: {e}") from e
    robot = tree.getroot()
    if robot.tag != "robot":
        raise ObjectAssetError(f"{urdf}: malformed URDF: root element is <{robot.tag}>, expected <robot>")

    meta: dict = {}
    meta_path = root / "meta.json"
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise ObjectAssetError(f"{meta_path}: not valid JSON: {e}") from e
    semantics = _read_semantics(root / "semantics.txt")

    links, geoms = [], {}
    for link in robot.findall("link"):
        name = link.get("name")
        if not name:
            raise ObjectAssetError(f"{urdf}: a <link> has no name")
        if name in geoms:
            raise ObjectAssetError(f"{urdf}: duplicate link name {name!r}")
        links.append(name)
        for vis in link.findall("visual"):
            _parse_geometry(vis, urdf, name)  # validates mesh files exist
        geoms[name] = [_parse_geometry(col, urdf, name) for col in link.findall("collision")]
    if not links:
        raise ObjectAssetError(f"{urdf}: malformed URDF: no <link>")

    joint_defs, joints = [], []
    for j in robot.findall("joint"):
        name, jtype = j.get("name"), j.get("type")
        parent, child = j.find("parent"), j.find("child")
        if not name or jtype is None or parent is None or child is None:
            raise ObjectAssetError(f"{urdf}: joint {name!r} needs a name, a type, a parent and a child")
        parent_name, child_name = parent.get("link"), child.get("link")
        for ln in (parent_name, child_name):
            if ln not in geoms:
                raise ObjectAssetError(f"{urdf}: joint {name!r} names unknown link {ln!r}")
        axis_el = j.find("axis")
        axis = _floats(axis_el.get("xyz") if axis_el is not None else "1 0 0", 3, f"joint {name!r} axis", urdf)
        if jtype in MOVABLE_TYPES:
            norm = np.linalg.norm(axis)
            if norm < 1e-9:
                raise ObjectAssetError(f"{urdf}: joint {name!r} has a zero axis")
            axis = axis / norm
        lower = upper = 0.0
        if jtype in ("revolute", "prismatic"):
            limit = j.find("limit")
            if limit is None or limit.get("lower") is None or limit.get("upper") is None:
                raise ObjectAssetError(f"{urdf}: joint {name!r} ({jtype}) has no lower/upper limit")
            try:
                lower, upper = float(limit.get("lower")), float(limit.get("upper"))
            except ValueError as e:
                raise ObjectAssetError(
                    f"{urdf}: joint {name!r} has non-numeric limits lower={limit.get('lower')!r} "
                    f"upper={limit.get('upper')!r}") from e
            if not (math.isfinite(lower) and math.isfinite(upper)):
                raise ObjectAssetError(f"{urdf}: joint {name!r} has non-finite limits [{lower}, {upper}]")
            if lower >= upper:
                raise ObjectAssetError(f"{urdf}: joint {name!r} has inverted or empty limits "
                                       f"lower={lower} >= upper={upper}")
        elif jtype == "continuous":
            lower, upper = -math.pi, math.pi
        elif jtype not in ("fixed", "floating", "planar"):
            raise ObjectAssetError(f"{urdf}: joint {name!r} has unknown type {jtype!r}")
        joint_defs.append(_JointDef(name, jtype, parent_name, child_name, _origin(j.find("origin"), urdf),
                                    axis, lower, upper))
    movable = [jd for jd in joint_defs if jd.type in MOVABLE_TYPES]
    if not movable:
        raise ObjectAssetError(f"{urdf}: no movable joint (revolute, prismatic or continuous); "
                               "an articulated object needs at least one")

    category = meta.get("model_cat", "")
    asset = ArticulatedObjectAsset(
        name=str(meta.get("model_id", root.name)), category=category, root=root, urdf_path=urdf,
        scale=1.0, joints=(), source=meta.get("source", "partnet-mobility"), meta=meta,
        _links=links, _geoms=geoms, _joint_defs=joint_defs)
    if scale is None:
        if "scale" in meta:
            scale = float(meta["scale"])
        elif category in TYPICAL_SIZE:
            extent = float(np.max(np.ptp(asset.bounds(), axis=0)))
            scale = TYPICAL_SIZE[category] / extent if extent > 0 else 1.0
        else:
            scale = 1.0
    if not (scale > 0 and math.isfinite(scale)):
        raise ObjectAssetError(f"{root}: scale must be a positive number, got {scale!r}")
    asset.scale = float(scale)
    for jd in movable:
        s = asset.scale if jd.type == "prismatic" else 1.0
        joints.append(JointInfo(jd.name, "prismatic" if jd.type == "prismatic" else "revolute",
                                jd.lower * s, jd.upper * s, jd.parent, jd.child,
                                tuple(float(a) for a in jd.axis), semantics.get(jd.child, "")))
    asset.joints = tuple(joints)
    handles = meta.get("actaim2", {}).get("handles", [])
    asset.handles = tuple({**h, "grasp": [float(v) * asset.scale for v in h["grasp"]]} for h in handles)
    return asset

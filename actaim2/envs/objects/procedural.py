"""Procedural articulated objects for the six categories of ActAIM2.

Every instance is deterministic in ``(category, index)``, has realistic
dimensions (metres), and is written in the PartNet-Mobility folder format
(``mobility.urdf``, ``meta.json``, ``semantics.txt``) so that the same loader
(:func:`actaim2.envs.objects.load_partnet_mobility`) serves procedural objects
and the real dataset.

Object frame: the front of the object faces ``-x`` (towards the robot), ``z``
is up and the object stands on ``z = 0``. Collision geometry is the union of
the convex boxes, cylinders and spheres that also make up the visuals.

Examples:
    >>> from actaim2.envs.objects import procedural_object
    >>> asset = procedural_object("storage_furniture", 0)  # doctest: +SKIP
    >>> [j.type for j in asset.joints]  # doctest: +SKIP
    ['prismatic', 'prismatic']
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .urdf import URDF, Link

#: Bump when the generators change, so cached instances are rebuilt.
GENERATOR_VERSION = 3

#: The six categories, with the PartNet-Mobility ``model_cat`` name of each.
CATEGORIES: dict[str, str] = {
    "faucet": "Faucet",
    "table": "Table",
    "storage_furniture": "StorageFurniture",
    "door": "Door",
    "refrigerator": "Refrigerator",
    "switch": "Switch",
}

#: Number of procedural instances per category (deterministic indices ``0..N-1``).
INSTANCES_PER_CATEGORY = 8

_WOODS = [(0.62, 0.45, 0.30), (0.80, 0.68, 0.50), (0.40, 0.28, 0.18), (0.90, 0.90, 0.88),
          (0.30, 0.33, 0.38), (0.55, 0.60, 0.52), (0.75, 0.55, 0.42), (0.20, 0.22, 0.25)]
_METALS = [(0.75, 0.75, 0.78), (0.45, 0.45, 0.48), (0.85, 0.75, 0.40), (0.15, 0.15, 0.15)]
_APPLIANCE = [(0.93, 0.93, 0.93), (0.70, 0.72, 0.74), (0.20, 0.20, 0.22), (0.80, 0.20, 0.20),
              (0.55, 0.75, 0.85)]


def _rgba(rgb, a: float = 1.0):
    return (*rgb, a)


@dataclass
class Design:
    """A generated object before it is written to disk."""

    category: str
    index: int
    urdf: URDF
    semantics: list[tuple[str, str, str]] = field(default_factory=list)
    handles: list[dict] = field(default_factory=list)
    params: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.category}_{self.index:03d}"


def _rng(category: str, index: int) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(f"actaim2/{category}/{index}".encode()))


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


# --- shared parts -------------------------------------------------------------------------

def _add_handle(link: Link, rng: np.random.Generator, kind: str, at: tuple[float, float, float],
                *, length: float, vertical: bool, rgba) -> tuple[float, float, float]:
    """Add a handle on a front face (facing -x) at ``at``; return the grasp point (link frame)."""
    x, y, z = at
    if kind == "knob":
        r = _u(rng, 0.012, 0.02)
        link.cylinder(0.006, 0.03, (x - 0.015, y, z), rgba, rpy=(0, math.pi / 2, 0), name="handle_stem")
        link.sphere(r, (x - 0.03 - r * 0.5, y, z), rgba, name="handle_knob")
        return (x - 0.03 - r * 0.5, y, z)
    standoff = _u(rng, 0.03, 0.045)
    thick = _u(rng, 0.010, 0.016)
    along = (0.0, 0.0, 1.0) if vertical else (0.0, 1.0, 0.0)
    if kind == "round":
        rpy = (0.0, 0.0, 0.0) if vertical else (math.pi / 2, 0.0, 0.0)
        link.cylinder(thick / 2, length, (x - standoff, y, z), rgba, rpy=rpy, name="handle_bar")
    else:  # "bar"
        size = (thick, thick, length) if vertical else (thick, length, thick)
        link.box(size, (x - standoff, y, z), rgba, name="handle_bar")
    for s in (-1, 1):
        off = 0.4 * length * s
        px, py, pz = x - standoff / 2, y + along[1] * off, z + along[2] * off
        link.box((standoff, 0.01, 0.01), (px, py, pz), rgba, name="handle_post")
    return (x - standoff, y, z)


def _shell(base: Link, *, w: float, d: float, h: float, z0: float, t: float, rgba) -> None:
    """An open-fronted box carcass: back, sides, top and bottom plates, from ``z0`` to ``z0+h``."""
    base.box((t, w, h), (d / 2 - t / 2, 0, z0 + h / 2), rgba, name="body_back")
    for s in (-1, 1):
        base.box((d, t, h), (0, s * (w / 2 - t / 2), z0 + h / 2), rgba, name="body_side")
    base.box((d, w, t), (0, 0, z0 + h - t / 2), rgba, name="body_top")
    base.box((d, w, t), (0, 0, z0 + t / 2), rgba, name="body_bottom")


def _add_drawer(doc: URDF, design: Design, rng, *, parent: str, idx: int, front_x: float,
                yc: float, zc: float, width: float, height: float, depth: float, t: float,
                rgba, handle_rgba, handle_kind: str) -> None:
    name = f"drawer_{idx}"
    link = doc.link(name)
    c = 0.004
    fw, fh = width - 2 * c, height - 2 * c
    link.box((t, fw, fh), (0, 0, 0), rgba, name="drawer_front")
    tray_d = depth - 0.02
    side_h = 0.6 * fh
    bottom_z = -fh / 2 + t / 2
    link.box((tray_d, fw - 2 * t, t), (t / 2 + tray_d / 2, 0, bottom_z), rgba, name="drawer_bottom")
    for s in (-1, 1):
        link.box((tray_d, t, side_h), (t / 2 + tray_d / 2, s * (fw / 2 - t / 2 - c), -fh / 2 + side_h / 2),
                 rgba, name="drawer_side")
    link.box((t, fw - 2 * t, side_h), (t / 2 + tray_d - t / 2, 0, -fh / 2 + side_h / 2), rgba,
             name="drawer_back")
    length = min(_u(rng, 0.08, 0.2), 0.6 * fw)
    grasp = _add_handle(link, rng, handle_kind, (-t / 2, 0, _u(rng, -0.1, 0.25) * fh),
                        length=length, vertical=False, rgba=handle_rgba)
    travel = round(_u(rng, 0.65, 0.85) * tray_d, 4)
    doc.joint(f"joint_{name}", "prismatic", parent, name, (front_x + t / 2, yc, zc),
              axis=(-1, 0, 0), lower=0.0, upper=travel)
    design.semantics.append((name, "slider", "drawer"))
    design.handles.append({"link": name, "joint": f"joint_{name}", "grasp": list(grasp),
                           "approach": [1.0, 0.0, 0.0], "kind": handle_kind, "bar_axis": [0.0, 1.0, 0.0]})


def _add_hinged_door(doc: URDF, design: Design, rng, *, parent: str, idx: int, front_x: float,
                     y_hinge: float, side: int, zc: float, width: float, height: float, t: float,
                     max_angle: float, rgba, handle_rgba, handle_kind: str,
                     handle_height: float | None = None) -> None:
    """A panel hinged on a vertical axis at ``y_hinge``, opening towards the robot; ``side=+1`` if the
    panel extends to +y.

    ``handle_height``: the handle's height on the panel, a share of the panel's height from its
    centre (0.35: near its top edge); None draws it within 0.1 of the centre.
    """
    name = f"door_{idx}"
    link = doc.link(name)
    c = 0.004
    pw, ph = width - 2 * c, height - 2 * c
    link.box((t, pw, ph), (t / 2, side * (c + pw / 2), 0), rgba, name="door_panel")
    length = min(_u(rng, 0.12, 0.35), 0.6 * ph)
    hz = _u(rng, -0.1, 0.1) * ph  # drawn either way, so that every later draw of the design stays the same
    if handle_height is not None:
        hz = handle_height * ph
        length = min(length, ph - 2 * abs(hz) - 0.02)  # the handle stays on the panel
    grasp = _add_handle(link, rng, handle_kind, (0.0, side * (c + pw - 0.05), hz),
                        length=length, vertical=True, rgba=handle_rgba)
    # side=+1 (hinge on -y, panel to +y): +z rotation swings the free edge to -x (towards the robot).
    doc.joint(f"joint_{name}", "revolute", parent, name, (front_x - t - 0.002, y_hinge, zc),
              axis=(0, 0, float(side)), lower=0.0, upper=round(max_angle, 4))
    design.semantics.append((name, "hinge", "door"))
    design.handles.append({"link": name, "joint": f"joint_{name}", "grasp": list(grasp),
                           "approach": [1.0, 0.0, 0.0], "kind": handle_kind, "bar_axis": [0.0, 0.0, 1.0]})


# --- categories ---------------------------------------------------------------------------

def _storage_furniture(index: int) -> Design:
    rng = _rng("storage_furniture", index)
    doc = URDF(f"storage_furniture_{index:03d}")
    design = Design("storage_furniture", index, doc)
    w, d, h = _u(rng, 0.4, 0.8), _u(rng, 0.35, 0.5), _u(rng, 0.45, 0.85)
    t = 0.018
    wood = _rgba(_WOODS[index % len(_WOODS)])
    front = _rgba(_WOODS[(index * 3 + 1) % len(_WOODS)])
    metal = _rgba(_METALS[index % len(_METALS)])
    layouts = [["drawer", "drawer"], ["door"], ["drawer", "drawer", "drawer"], ["double_door"],
               ["drawer", "door"], ["drawer"], ["drawer", "double_door"], ["door", "drawer"]]
    layout = layouts[index % len(layouts)]
    handle_kinds = ["bar", "round", "knob"]
    base = doc.link("base")
    _shell(base, w=w, d=d, h=h, z0=0.0, t=t, rgba=wood)
    inner_h = h - 2 * t
    weights = np.array([0.5 if k == "drawer" else 1.0 for k in layout])
    heights = inner_h * weights / weights.sum()
    z = t
    n_drawer = n_door = 0
    for k, (kind, ch) in enumerate(zip(layout, heights, strict=False)):
        zc = z + ch / 2
        if k > 0:
            base.box((d - t, w - 2 * t, t), (0, 0, z), wood, name="body_divider")
        hk = handle_kinds[(index + k) % 3]
        if kind == "drawer":
            _add_drawer(doc, design, rng, parent="base", idx=n_drawer, front_x=-d / 2, yc=0.0, zc=zc,
                        width=w - 2 * t, height=ch, depth=d - 2 * t, t=t, rgba=front,
                        handle_rgba=metal, handle_kind=hk)
            n_drawer += 1
        else:
            hk = "bar" if hk == "knob" and ch > 0.3 else hk
            max_angle = _u(rng, 1.3, 1.75)
            if kind == "door":
                side = 1 if (index + k) % 2 == 0 else -1
                _add_hinged_door(doc, design, rng, parent="base", idx=n_door, front_x=-d / 2,
                                 y_hinge=-side * w / 2, side=side, zc=zc, width=w, height=ch, t=t,
                                 max_angle=max_angle, rgba=front, handle_rgba=metal, handle_kind=hk)
                n_door += 1
            else:
                for side in (1, -1):
                    _add_hinged_door(doc, design, rng, parent="base", idx=n_door, front_x=-d / 2,
                                     y_hinge=-side * w / 2, side=side, zc=zc, width=w / 2, height=ch,
                                     t=t, max_angle=max_angle, rgba=front, handle_rgba=metal,
                                     handle_kind=hk)
                    n_door += 1
        z += ch
    design.params = {"width": w, "depth": d, "height": h, "layout": layout}
    return design


def _table(index: int) -> Design:
    rng = _rng("table", index)
    doc = URDF(f"table_{index:03d}")
    design = Design("table", index, doc)
    w, d, h = _u(rng, 0.7, 1.2), _u(rng, 0.5, 0.75), _u(rng, 0.55, 0.76)
    top_t, leg = _u(rng, 0.025, 0.04), _u(rng, 0.035, 0.06)
    wood = _rgba(_WOODS[(index + 2) % len(_WOODS)])
    front = _rgba(_WOODS[(index + 5) % len(_WOODS)])
    metal = _rgba(_METALS[(index + 1) % len(_METALS)])
    base = doc.link("base")
    base.box((d, w, top_t), (0, 0, h - top_t / 2), wood, name="table_top")
    for sx in (-1, 1):
        for sy in (-1, 1):
            base.box((leg, leg, h - top_t), (sx * (d / 2 - leg), sy * (w / 2 - leg), (h - top_t) / 2),
                     wood, name="table_leg")
    n_drawers = 1 + index % 2 + (1 if index % 4 == 3 else 0)
    dh = _u(rng, 0.09, 0.14)
    t = 0.015
    housing_d = d - 2 * leg - 0.01
    zc = h - top_t - dh / 2 - 0.004
    span = w - 2 * leg - 0.04
    dw = span / n_drawers
    bottom_z = h - top_t - dh - t / 2 - 0.006
    base.box((housing_d, span, t), (0, 0, bottom_z), wood, name="housing_bottom")
    base.box((t, span, dh + t), (housing_d / 2 - t / 2 + 0.002, 0, h - top_t - (dh + t) / 2), wood,
             name="housing_back")
    for k in range(n_drawers + 1):
        y = -span / 2 + k * dw
        base.box((housing_d, t, dh), (0, y, h - top_t - dh / 2), wood, name="housing_side")
    for k in range(n_drawers):
        yc = -span / 2 + (k + 0.5) * dw
        _add_drawer(doc, design, rng, parent="base", idx=k, front_x=-housing_d / 2, yc=yc, zc=zc,
                    width=dw - t, height=dh, depth=housing_d - t, t=t, rgba=front, handle_rgba=metal,
                    handle_kind=["knob", "bar", "round"][(index + k) % 3])
    design.params = {"width": w, "depth": d, "height": h, "drawers": n_drawers}
    return design


def _refrigerator(index: int) -> Design:
    rng = _rng("refrigerator", index)
    doc = URDF(f"refrigerator_{index:03d}")
    design = Design("refrigerator", index, doc)
    w, d, h = _u(rng, 0.45, 0.65), _u(rng, 0.45, 0.6), _u(rng, 0.8, 1.45)
    t = 0.03
    body = _rgba(_APPLIANCE[index % len(_APPLIANCE)])
    metal = _rgba(_METALS[(index + 2) % len(_METALS)])
    base = doc.link("base")
    _shell(base, w=w, d=d, h=h, z0=0.0, t=t, rgba=body)
    two_doors = index % 2 == 1
    side = 1 if index % 4 < 2 else -1
    max_angle = _u(rng, 1.4, 1.9)
    hk = ["bar", "round"][index % 2]
    if two_doors:
        split = _u(rng, 0.3, 0.4)
        zs = [(0.0, h * split), (h * split, h)]
        base.box((d - t, w - 2 * t, t), (0, 0, h * split), body, name="body_divider")
    else:
        zs = [(0.0, h)]
    # two doors: each handle near the split between them (the lower door's near its top, the upper's near its
    # bottom), as on a fridge-freezer, so that both stand where the arm reaches with a horizontal approach
    at = [0.35, -0.35] if two_doors else [None]
    for k, (z0, z1) in enumerate(zs):
        _add_hinged_door(doc, design, rng, parent="base", idx=k, front_x=-d / 2, y_hinge=-side * w / 2,
                         side=side, zc=(z0 + z1) / 2, width=w, height=z1 - z0, t=0.04,
                         max_angle=max_angle, rgba=body, handle_rgba=metal, handle_kind=hk, handle_height=at[k])
    design.params = {"width": w, "depth": d, "height": h, "doors": len(zs)}
    return design


def _door(index: int) -> Design:
    rng = _rng("door", index)
    doc = URDF(f"door_{index:03d}")
    design = Design("door", index, doc)
    # Scaled to the robot as SAPIEN's PartNet-Mobility doors are (about 0.6 of full size).
    W, H = _u(rng, 0.5, 0.7), _u(rng, 1.0, 1.3)
    post, depth, t = 0.05, 0.08, 0.035
    frame = _rgba(_WOODS[(index + 4) % len(_WOODS)])
    panel = _rgba(_WOODS[(index * 5 + 3) % len(_WOODS)])
    metal = _rgba(_METALS[index % len(_METALS)])
    base = doc.link("base")
    for s in (-1, 1):
        base.box((depth, post, H + post), (0, s * (W / 2 + post / 2), (H + post) / 2), frame, name="door_post")
    base.box((depth, W + 2 * post, post), (0, 0, H + post / 2), frame, name="door_lintel")
    base.box((0.3, W + 2 * post + 0.3, 0.02), (0.0, 0.0, 0.01), frame, name="door_sill")
    side = 1 if index % 2 == 0 else -1
    opens_toward = index % 4 < 2
    max_angle = _u(rng, 0.9, 1.1) if opens_toward else _u(rng, 1.2, 1.6)
    door = doc.link("door_0")
    c = 0.006
    pw, ph = W - 2 * c, H - 0.03
    door.box((t, pw, ph), (0, side * (c + pw / 2), ph / 2 + 0.025), panel, name="door_panel")
    handle_z = _u(rng, 0.5, 0.62) * H
    handle_y = side * (c + pw - 0.08)
    # The lever turns about the door's normal on even instances; it is fixed on odd ones.
    lever_len = _u(rng, 0.09, 0.13)
    axis_z = float(side) if opens_toward else -float(side)
    doc.joint("joint_door_0", "revolute", "base", "door_0", (0, -side * W / 2, 0.0),
              axis=(0, 0, axis_z), lower=0.0, upper=round(max_angle, 4))
    design.semantics.append(("door_0", "hinge", "door"))
    rosette_x = -t / 2 - 0.01
    door.cylinder(0.025, 0.02, (rosette_x, handle_y, handle_z), metal, rpy=(0, math.pi / 2, 0), name="handle_rosette")
    lever_rgba = metal
    if index % 2 == 0:
        lever = doc.link("handle_0")
        lever.box((0.02, lever_len, 0.018), (-0.035, -side * lever_len / 2, 0), lever_rgba, name="handle_lever")
        lever.cylinder(0.008, 0.03, (-0.02, 0, 0), lever_rgba, rpy=(0, math.pi / 2, 0), name="handle_spindle")
        doc.joint("joint_handle_0", "revolute", "door_0", "handle_0", (rosette_x, handle_y, handle_z),
                  axis=(-1, 0, 0), lower=0.0, upper=round(_u(rng, 0.6, 0.9), 4))
        design.semantics.append(("handle_0", "hinge", "handle"))
        design.handles.append({"link": "handle_0", "joint": "joint_handle_0",
                               "grasp": [-0.035, -side * lever_len * 0.7, 0.0], "approach": [1.0, 0.0, 0.0],
                               "kind": "lever"})
    else:
        door.box((0.02, lever_len, 0.018), (rosette_x - 0.025, handle_y - side * lever_len / 2, handle_z),
                 lever_rgba, name="handle_lever")
    design.handles.append({"link": "door_0", "joint": "joint_door_0",
                           "grasp": [rosette_x - 0.025, handle_y - side * lever_len * 0.6, handle_z],
                           "approach": [1.0, 0.0, 0.0], "kind": "lever"})
    design.params = {"width": W, "height": H, "opens_toward_robot": opens_toward}
    return design


def _faucet(index: int) -> Design:
    rng = _rng("faucet", index)
    doc = URDF(f"faucet_{index:03d}")
    design = Design("faucet", index, doc)
    cw, cd, ch = _u(rng, 0.4, 0.6), _u(rng, 0.3, 0.45), _u(rng, 0.4, 0.48)
    counter = _rgba(_APPLIANCE[(index + 1) % len(_APPLIANCE)])
    chrome = _rgba(_METALS[index % len(_METALS)])
    accent = _rgba([(0.8, 0.15, 0.15), (0.15, 0.3, 0.8), (0.9, 0.9, 0.9), (0.1, 0.1, 0.1)][index % 4])
    base = doc.link("base")
    base.box((cd, cw, ch), (0, 0, ch / 2), counter, name="counter")
    base.box((cd * 0.5, cw * 0.55, 0.01), (-cd * 0.1, 0, ch + 0.005), (0.6, 0.62, 0.65, 1.0), name="sink")
    bx = cd * 0.28
    br, bh = _u(rng, 0.018, 0.03), _u(rng, 0.12, 0.24)
    base.cylinder(br, bh, (bx, 0, ch + bh / 2), chrome, name="faucet_body")
    spout = _u(rng, 0.12, 0.2)
    base.box((spout, 0.022, 0.022), (bx - spout / 2, 0, ch + bh - 0.02), chrome, name="faucet_spout")
    variant = index % 4
    if variant in (0, 1):  # single lever on top of the body
        lever = doc.link("lever_0")
        L = _u(rng, 0.07, 0.11)
        lever.cylinder(br * 0.8, 0.03, (0, 0, 0.015), chrome, name="lever_hub")
        lever.box((L, 0.016, 0.012), (-L / 2, 0, 0.03), accent, name="handle_lever")
        if variant == 0:  # turns left / right about the vertical axis
            doc.joint("joint_lever_0", "revolute", "base", "lever_0", (bx, 0, ch + bh), axis=(0, 0, 1),
                      lower=-round(_u(rng, 0.7, 1.0), 4), upper=round(_u(rng, 0.7, 1.0), 4))
        else:  # lifts up / down about a horizontal axis
            doc.joint("joint_lever_0", "revolute", "base", "lever_0", (bx, 0, ch + bh), axis=(0, 1, 0),
                      lower=-round(_u(rng, 0.1, 0.25), 4), upper=round(_u(rng, 0.5, 0.8), 4))
        design.semantics.append(("lever_0", "hinge", "switch"))
        design.handles.append({"link": "lever_0", "joint": "joint_lever_0", "grasp": [-0.8 * L, 0, 0.03],
                               "approach": [0.0, 0.0, -1.0], "kind": "lever"})
    else:  # one or two knobs / cross handles on the counter beside the spout
        ys = [-1, 1] if variant == 2 else [1]
        for k, s in enumerate(ys):
            knob = doc.link(f"knob_{k}")
            kr = _u(rng, 0.02, 0.03)
            knob.cylinder(kr, 0.04, (0, 0, 0.02), chrome, name="handle_knob")
            knob.box((0.012, 2.6 * kr, 0.015), (0, 0, 0.047), accent, name="handle_fin")
            y = s * _u(rng, 0.09, 0.13)
            doc.joint(f"joint_knob_{k}", "revolute", "base", f"knob_{k}", (bx, y, ch), axis=(0, 0, 1),
                      lower=-round(_u(rng, 1.2, 1.6), 4), upper=round(_u(rng, 1.2, 1.6), 4))
            design.semantics.append((f"knob_{k}", "hinge", "switch"))
            design.handles.append({"link": f"knob_{k}", "joint": f"joint_knob_{k}", "grasp": [0, 0, 0.047],
                                   "approach": [0.0, 0.0, -1.0], "kind": "knob"})
    design.params = {"counter_height": ch, "variant": ["lever_turn", "lever_lift", "two_knobs", "one_knob"][variant]}
    return design


def _switch(index: int) -> Design:
    rng = _rng("switch", index)
    doc = URDF(f"switch_{index:03d}")
    design = Design("switch", index, doc)
    ww, wd, wh = _u(rng, 0.4, 0.6), 0.1, _u(rng, 0.75, 0.95)
    wall = _rgba(_APPLIANCE[(index + 3) % len(_APPLIANCE)])
    plate_rgba = _rgba([(0.95, 0.95, 0.92), (0.2, 0.2, 0.2), (0.8, 0.75, 0.6), (0.6, 0.6, 0.65)][index % 4])
    key_rgba = _rgba([(0.9, 0.9, 0.9), (0.3, 0.3, 0.3), (0.85, 0.2, 0.2), (0.2, 0.5, 0.85)][(index + 1) % 4])
    base = doc.link("base")
    base.box((wd, ww, wh), (wd / 2, 0, wh / 2), wall, name="wall")
    kind = ["rocker", "toggle", "button"][index % 3]
    n = 1 + (index // 3) % 3
    pz = _u(rng, 0.48, 0.6)
    pitch = _u(rng, 0.07, 0.09)
    pw, ph = pitch * n + 0.03, _u(rng, 0.11, 0.13)
    base.box((0.01, pw, ph), (-0.005, 0, pz), plate_rgba, name="switch_plate")
    for k in range(n):
        y = (k - (n - 1) / 2) * pitch
        name = f"switch_{k}"
        link = doc.link(name)
        if kind == "rocker":
            link.box((0.014, 0.04, 0.065), (-0.007, 0, 0), key_rgba, name="handle_rocker")
            a = round(_u(rng, 0.18, 0.26), 4)
            doc.joint(f"joint_{name}", "revolute", "base", name, (-0.01, y, pz), axis=(0, 1, 0), lower=-a, upper=a)
            grasp, approach = [-0.014, 0, 0.02], [1.0, 0.0, 0.0]
            sem = ("hinge", "switch")
        elif kind == "toggle":
            link.cylinder(0.012, 0.01, (-0.005, 0, 0), (0.5, 0.5, 0.5, 1), rpy=(0, math.pi / 2, 0), name="toggle_nut")
            link.box((0.04, 0.009, 0.009), (-0.03, 0, 0), key_rgba, name="handle_bat")
            a = round(_u(rng, 0.4, 0.6), 4)
            doc.joint(f"joint_{name}", "revolute", "base", name, (-0.01, y, pz), axis=(0, 1, 0), lower=-a, upper=a)
            grasp, approach = [-0.045, 0, 0], [0.0, 0.0, -1.0]
            sem = ("hinge", "switch")
        else:
            r = _u(rng, 0.012, 0.02)
            link.cylinder(r, 0.025, (-0.0125, 0, 0), key_rgba, rpy=(0, math.pi / 2, 0), name="handle_button")
            travel = round(_u(rng, 0.01, 0.016), 4)
            doc.joint(f"joint_{name}", "prismatic", "base", name, (-0.01, y, pz), axis=(1, 0, 0),
                      lower=0.0, upper=travel)
            grasp, approach = [-0.025, 0, 0], [1.0, 0.0, 0.0]
            sem = ("slider", "button")
        design.semantics.append((name, *sem))
        design.handles.append({"link": name, "joint": f"joint_{name}", "grasp": grasp,
                               "approach": approach, "kind": kind})
    design.params = {"kind": kind, "count": n, "plate_height": pz}
    return design


_GENERATORS = {
    "faucet": _faucet,
    "table": _table,
    "storage_furniture": _storage_furniture,
    "door": _door,
    "refrigerator": _refrigerator,
    "switch": _switch,
}


def generate(category: str, index: int) -> Design:
    """Build the design of instance ``index`` of ``category`` (deterministic).

    Raises:
        ValueError: unknown category or negative index.
    """
    if category not in _GENERATORS:
        raise ValueError(f"unknown category {category!r}; expected one of {sorted(_GENERATORS)}")
    if index < 0:
        raise ValueError(f"instance index must be >= 0, got {index}")
    design = _GENERATORS[category](int(index))
    for link in design.urdf.links:
        if not any(j.child == link.name for j in design.urdf.joints) and link.name != "base":
            raise AssertionError(f"{design.name}: link {link.name} has no parent joint")
    for name, _, _ in design.semantics:
        if name not in {link.name for link in design.urdf.links}:
            raise AssertionError(f"{design.name}: semantics names unknown link {name}")
    known = {link.name for link in design.urdf.links}
    design.semantics.extend((n, "static", "base") for n in sorted(known - {s[0] for s in design.semantics}))
    return design


def default_cache_dir() -> Path:
    """Where procedural instances are written: ``$ACTAIM2_CACHE`` or ``~/.cache/actaim2``."""
    root = os.environ.get("ACTAIM2_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "actaim2")
    return Path(root) / f"objects-v{GENERATOR_VERSION}"


def write_design(design: Design, cache_dir: str | os.PathLike | None = None) -> Path:
    """Write ``design`` as a PartNet-Mobility folder and return the folder.

    The folder is written to a temporary sibling and renamed into place, so a
    reader never sees a half-written instance. An existing folder is reused.
    """
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = root / design.name
    if (target / "mobility.urdf").exists() and (target / "meta.json").exists():
        return target
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{design.name}-", dir=root))
    try:
        (tmp / "mobility.urdf").write_text(design.urdf.to_xml())
        meta = {
            "model_cat": CATEGORIES[design.category],
            "model_id": design.name,
            "source": "actaim2-procedural",
            "generator_version": GENERATOR_VERSION,
            "scale": 1.0,
            "actaim2": {"category": design.category, "index": design.index,
                        "handles": design.handles, "params": design.params},
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        (tmp / "semantics.txt").write_text("".join(f"{a} {b} {c}\n" for a, b, c in design.semantics))
        try:
            os.replace(tmp, target)
        except OSError:  # another process won the race: its copy is identical
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target

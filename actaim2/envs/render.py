"""Render an object's camera views to PNG files and a labelled contact sheet."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from .. import keys


def depth_to_image(depth: np.ndarray) -> np.ndarray:
    """Colour-free visualisation of a depth map in metres (0 = no return): the nearest is bright."""
    d = np.asarray(depth, dtype=np.float32).squeeze(-1)
    valid = d > 0
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo, hi = float(d[valid].min()), float(d[valid].max())
    g = np.where(valid, 1.0 - (d - lo) / max(hi - lo, 1e-6), 0.0)
    return np.repeat((np.clip(g, 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)


def contact_sheet(rows: list[list[np.ndarray]], *, labels: list[str] | None = None,
                  col_labels: list[str] | None = None, pad: int = 4) -> Image.Image:
    """Tile ``rows`` of HxWx3 uint8 images into one picture with optional row / column labels."""
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    label_w = 0 if not labels else 8 + 7 * max(len(s) for s in labels)
    top = 16 if col_labels else 0
    sheet = Image.new("RGB", (label_w + ncol * (w + pad) + pad, top + len(rows) * (h + pad) + pad), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for c, text in enumerate(col_labels or []):
        draw.text((label_w + pad + c * (w + pad), 2), text, fill=(0, 0, 0))
    for r, row in enumerate(rows):
        y = top + pad + r * (h + pad)
        if labels:
            draw.text((4, y + h // 2 - 5), labels[r], fill=(0, 0, 0))
        for c, img in enumerate(row):
            sheet.paste(Image.fromarray(np.asarray(img, np.uint8)), (label_w + pad + c * (w + pad), y))
    return sheet


def render_object(obj: str, out_dir: str | os.PathLike, *, width: int = 128, height: int = 128,
                  num_cameras: int = 5, hide_robot: bool = False) -> dict:
    """Build the scene of ``obj``, render every camera, write PNGs and ``contact_sheet.png``.

    Returns ``{"object", "images": [paths], "contact_sheet": path}``.
    """
    from .maniskill_env import ManiSkillEnv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = ManiSkillEnv("ActAIM2-Articulated-v1", object=obj, obs_mode="rgbd", camera_width=width,
                       camera_height=height, num_cameras=num_cameras, include_validation=False)
    try:
        env.reset()
        td = env.capture(hide_robot=hide_robot)[0]
        names = env.camera_names
    finally:
        env.close()
    rgb = td.get(keys.RGB).cpu().numpy()
    depth = td.get(keys.DEPTH).cpu().numpy()
    paths = []
    for i, name in enumerate(names):
        p = out / f"{name}_rgb.png"
        Image.fromarray(rgb[i]).save(p)
        Image.fromarray(depth_to_image(depth[i])).save(out / f"{name}_depth.png")
        paths.append(str(p))
    sheet = contact_sheet([list(rgb), [depth_to_image(d) for d in depth]], labels=["rgb", "depth"],
                          col_labels=names)
    sheet_path = out / "contact_sheet.png"
    sheet.save(sheet_path)
    return {"object": obj, "images": paths, "contact_sheet": str(sheet_path)}


def ortho_views_image(views, *, names=None, scale: int = 2) -> Image.Image:
    """One picture of RVT-style virtual views ``[V, C, S, S]``: RGB on top, depth below.

    Depth is drawn bright where near; empty pixels are black.
    """
    import torch

    v = views.detach().cpu() if isinstance(views, torch.Tensor) else torch.as_tensor(views)
    occ = v[:, 9] > 0
    rgb = [(v[i, :3].permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8) for i in range(v.shape[0])]
    depth = [np.repeat((np.where(occ[i].numpy(), 1.0 - v[i, 3].numpy(), 0.0) * 255).astype(np.uint8)[..., None], 3, -1)
             for i in range(v.shape[0])]
    if scale > 1:
        rgb = [np.kron(x, np.ones((scale, scale, 1), np.uint8)) for x in rgb]
        depth = [np.kron(x, np.ones((scale, scale, 1), np.uint8)) for x in depth]
    return contact_sheet([rgb, depth], labels=["rgb", "depth"], col_labels=list(names) if names else None)

"""Batched multi-view geometry in torch: back-projection, point-cloud fusion, orthographic views.

It all takes any leading batch shape, runs on CPU and GPU, and is differentiable where that makes sense. Conventions:

- Cameras are OpenCV pinhole cameras, ``intrinsics`` ``[..., V, 3, 3]`` and ``cam2world`` ``[..., V, 4, 4]`` (x right, y
  down, z forward); depth is in metres along the optical axis, 0 where there is no return.
- Pixel ``(u, v)`` covers ``[u, u + 1) x [v, v + 1)``; its centre, used for back-projection, is ``(u + 0.5, v + 0.5)``.
- Orthographic views (RVT's virtual views) look at a cube ``workspace`` of centre ``c`` and half-size ``h``.
  :class:`OrthoViews` defines each view by an orthonormal frame ``M`` (rows: image-column direction, image-row
  direction, viewing direction), so a point ``p`` has view coordinates ``M (p - c) / (2h) + 1/2`` in ``[0, 1]^3``:
  column, row (times the image size ``S``) and depth (0 nearest the virtual camera).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

# --- back-projection -------------------------------------------------------------------------

def backproject_depth(depth: torch.Tensor, intrinsics: torch.Tensor, cam2world: torch.Tensor) -> torch.Tensor:
    """World coordinates of every pixel, through its centre.

    Args:
        depth: ``[..., H, W, 1]`` or ``[..., H, W]`` metres.
        intrinsics: ``[..., 3, 3]``; cam2world: ``[..., 4, 4]`` (OpenCV camera frame).

    Returns:
        ``[..., H, W, 3]`` world points (pixels without depth give the camera centre).
    """
    if depth.shape[-1] == 1 and depth.dim() >= 3:
        depth = depth[..., 0]
    H, W = depth.shape[-2:]
    dev, dt = depth.device, torch.float32
    v, u = torch.meshgrid(torch.arange(H, device=dev, dtype=dt), torch.arange(W, device=dev, dtype=dt), indexing="ij")
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    d = depth.to(dt)
    x, y = (u + 0.5 - cx) / fx * d, (v + 0.5 - cy) / fy * d
    cam = torch.stack([x, y, d], -1)  # [..., H, W, 3]
    R = cam2world[..., None, :3, :3].to(dt)  # [..., 1, 3, 3]
    t = cam2world[..., None, None, :3, 3].to(dt)
    return torch.einsum("...ij,...hwj->...hwi", R.squeeze(-3), cam) + t


def project_points(points: torch.Tensor, intrinsics: torch.Tensor, cam2world: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates ``(u, v)`` (continuous; the pixel centre is at +0.5) and depth of world points.

    Args:
        points: ``[..., P, 3]``; intrinsics ``[..., 3, 3]``; cam2world ``[..., 4, 4]``.

    Returns:
        ``[..., P, 3]``: ``u``, ``v``, depth.
    """
    world2cam = torch.linalg.inv(cam2world.double()).to(points.dtype)
    cam = points @ world2cam[..., :3, :3].transpose(-1, -2) + world2cam[..., None, :3, 3]
    z = cam[..., 2:3]
    uv = (cam[..., :2] / z.clamp_min(1e-9)) * torch.stack(
        [intrinsics[..., 0, 0], intrinsics[..., 1, 1]], -1)[..., None, :] + torch.stack(
        [intrinsics[..., 0, 2], intrinsics[..., 1, 2]], -1)[..., None, :]
    return torch.cat([uv, z], -1)


# --- fixed-size sampling ---------------------------------------------------------------------

def sample_valid(mask: torch.Tensor, num: int, *, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pick ``num`` indices per row among the True entries of ``mask`` ``[B, M]``.

    Rows with at least ``num`` valid entries are sampled without replacement; rows with fewer repeat their valid entries
    cyclically. Returns ``(index [B, num], row_has_points [B])``."""
    B, M = mask.shape
    gen_device = generator.device if generator is not None else mask.device
    scores = torch.rand((B, M), generator=generator, device=gen_device).to(mask.device)
    scores = scores + mask.to(scores.dtype) * 2.0
    k = min(num, M)
    top = scores.topk(k, dim=1).indices  # valid ones first, in random order
    count = mask.sum(1)
    j = torch.arange(num, device=mask.device)
    pos = j[None, :] % count.clamp(min=1).clamp(max=k)[:, None]
    return top.gather(1, pos), count > 0


# --- fusion ----------------------------------------------------------------------------------

def voxel_downsample(points: torch.Tensor, colors: torch.Tensor, valid: torch.Tensor, voxel_size: float,
                     origin: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Average the points (and colours) that fall in each voxel, per batch row.

    Args:
        points ``[B, M, 3]``, colors ``[B, M, C]``, valid ``[B, M]``; ``origin`` ``[3]`` of the grid.

    Returns:
        ``(points [B, U, 3], colors [B, U, C], valid [B, U])``, padded to the most occupied voxels ``U`` of any row.
    """
    B, M, _ = points.shape
    if origin is None:
        big = torch.where(valid[..., None], points, torch.full_like(points, float("inf")))
        origin = big.reshape(-1, 3).min(0).values
        origin = torch.where(torch.isfinite(origin), origin, torch.zeros_like(origin))
    vox = torch.floor((points - origin) / voxel_size).to(torch.int64).clamp_min(0)
    dims = vox.reshape(-1, 3).max(0).values + 1
    key = ((torch.arange(B, device=points.device)[:, None] * dims[0] + vox[..., 0]) * dims[1] + vox[..., 1]) * dims[2] + vox[..., 2]
    key = key[valid]
    if key.numel() == 0:
        return points[:, :1] * 0, colors[:, :1] * 0, valid[:, :1] & False
    uniq, inverse = torch.unique(key, return_inverse=True)
    U_total = uniq.numel()
    cnt = torch.zeros(U_total, device=points.device).index_add_(0, inverse, torch.ones_like(inverse, dtype=torch.float32))
    sum_p = torch.zeros((U_total, 3), device=points.device).index_add_(0, inverse, points[valid].float())
    sum_c = torch.zeros((U_total, colors.shape[-1]), device=points.device).index_add_(0, inverse, colors[valid].float())
    row = uniq // (dims[0] * dims[1] * dims[2])
    per_row = torch.bincount(row, minlength=B)
    U = int(per_row.max())
    start = torch.cumsum(per_row, 0) - per_row
    slot = torch.arange(U_total, device=points.device) - start[row]
    out_p = torch.zeros((B, U, 3), device=points.device)
    out_c = torch.zeros((B, U, colors.shape[-1]), device=points.device)
    out_v = torch.zeros((B, U), dtype=torch.bool, device=points.device)
    out_p[row, slot] = sum_p / cnt[:, None]
    out_c[row, slot] = sum_c / cnt[:, None]
    out_v[row, slot] = True
    return out_p, out_c, out_v


def fuse_point_cloud(rgb: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, cam2world: torch.Tensor,
                     *, num_points: int = 8192, bounds: torch.Tensor | None = None, voxel_size: float | None = 0.005,
                     generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One world-frame RGB point cloud of fixed size from V RGB-D cameras.

    Args:
        rgb: ``[B, V, H, W, 3]`` uint8 (or float in [0, 1]).
        depth: ``[B, V, H, W, 1]`` metres (0 = no return).
        intrinsics: ``[B, V, 3, 3]``; cam2world: ``[B, V, 4, 4]``.
        num_points: points per cloud.
        bounds: ``[2, 3]`` workspace box; points outside are dropped.
        voxel_size: voxel edge for downsampling (metres), or None for none.
        generator: for reproducible sampling.

    Returns:
        ``points [B, N, 3]``, ``colors [B, N, 3]`` (float in [0, 1]) and ``mask [B, N]`` (False only in empty rows).
    """
    B = rgb.shape[0]
    pts = backproject_depth(depth, intrinsics, cam2world).reshape(B, -1, 3)
    col = rgb.reshape(B, -1, rgb.shape[-1])
    col = col.float() / 255.0 if not col.is_floating_point() else col.float()
    valid = (depth.reshape(B, -1) > 0)
    if bounds is not None:
        b = bounds.to(pts)
        valid &= ((pts >= b[0]) & (pts <= b[1])).all(-1)
    if voxel_size:
        pts, col, valid = voxel_downsample(pts, col, valid, voxel_size,
                                           origin=None if bounds is None else bounds[0].to(pts))
    idx, has = sample_valid(valid, num_points, generator=generator)
    points = pts.gather(1, idx[..., None].expand(-1, -1, 3))
    colors = col.gather(1, idx[..., None].expand(-1, -1, col.shape[-1]))
    mask = valid.gather(1, idx) & has[:, None]
    return points, colors, mask


# --- orthographic views ----------------------------------------------------------------------

#: Frames of RVT's five virtual views: rows are the image-column, image-row and viewing directions.
VIEW_FRAMES: dict[str, tuple[tuple[float, float, float], ...]] = {
    "top": ((0, -1, 0), (-1, 0, 0), (0, 0, -1)),    # from above, +x (away from the robot) is up
    "front": ((0, -1, 0), (0, 0, -1), (1, 0, 0)),   # from the robot's side, looking +x
    "back": ((0, 1, 0), (0, 0, -1), (-1, 0, 0)),
    "left": ((-1, 0, 0), (0, 0, -1), (0, -1, 0)),   # from +y
    "right": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),    # from -y
}


def _zbuffer(col: torch.Tensor, row: torch.Tensor, depth: torch.Tensor, inside: torch.Tensor, ids: torch.Tensor,
             S: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Z-buffered splatting into ``B x V`` images of ``S x S``: each of the ``[B, V, P]`` entries (pixel ``col``,
    ``row``; ``depth`` in [0, 1]; counted where ``inside``) lands in its pixel, the nearest kept (the largest ``ids`` on
    ties). Returns ``(winner, zbuf)``, each ``[B * V * S * S]``: the kept entry's id (-1: none) and depth."""
    B, V = col.shape[:2]
    slots = B * V * S * S
    pix = torch.arange(B * V, device=col.device).reshape(B, V, 1) * S * S + row.clamp(0, S - 1) * S + col.clamp(0, S - 1)
    pix = torch.where(inside, pix, torch.full_like(pix, slots)).reshape(-1)  # a dump slot
    d = torch.where(inside, depth, torch.full_like(depth, 2.0)).reshape(-1)
    zbuf = torch.full((slots + 1,), 3.0, device=col.device).scatter_reduce(0, pix, d, "amin")
    ids = ids.reshape(-1)
    front = (d <= zbuf[pix]) & inside.reshape(-1)
    winner = torch.full((slots + 1,), -1, dtype=torch.long, device=col.device).scatter_reduce(
        0, pix, torch.where(front, ids, torch.full_like(ids, -1)), "amax")
    return winner[:-1], zbuf[:-1]


#: Channels of a rendered view, in order.
VIEW_CHANNELS = ("r", "g", "b", "depth", "x", "y", "z", "u", "v", "occupancy")


@dataclass
class OrthoViews:
    """Orthographic virtual views of a cube workspace, and the maps between pixels and 3D points.

    Args:
        center: ``[3]`` workspace centre (world, metres).
        half_size: half the cube's edge (metres).
        image_size: ``S``, pixels per side of each view.
        views: names from :data:`VIEW_FRAMES` (default: all five).

    Examples:
        >>> import torch
        >>> ov = OrthoViews(center=torch.tensor([0.7, 0.0, 0.5]), half_size=0.5, image_size=64)
        >>> pix = ov.point_to_pixel(torch.tensor([[0.7, 0.0, 0.5]]))   # [1, 5, 2]
        >>> torch.allclose(pix, torch.full_like(pix, 32.0))
        True
    """

    center: torch.Tensor
    half_size: float
    image_size: int = 64
    views: tuple[str, ...] = tuple(VIEW_FRAMES)

    def __post_init__(self):
        self.center = torch.as_tensor(self.center, dtype=torch.float32)
        unknown = [v for v in self.views if v not in VIEW_FRAMES]
        if unknown:
            raise ValueError(f"unknown views {unknown}; choose from {list(VIEW_FRAMES)}")
        if self.half_size <= 0 or self.image_size < 2:
            raise ValueError("half_size must be > 0 and image_size >= 2")
        self.frames = torch.tensor([VIEW_FRAMES[v] for v in self.views], dtype=torch.float32)  # [V, 3, 3]

    @classmethod
    def from_bounds(cls, bounds: torch.Tensor, *, margin: float = 0.05, image_size: int = 64,
                    views: Sequence[str] = tuple(VIEW_FRAMES)) -> OrthoViews:
        """The smallest cube holding ``bounds`` ``[2, 3]`` plus ``margin`` on each side."""
        b = torch.as_tensor(bounds, dtype=torch.float32)
        return cls((b[0] + b[1]) / 2, float((b[1] - b[0]).max() / 2 + margin), image_size, tuple(views))

    @property
    def pixel_size(self) -> float:
        """Edge of one pixel (= one voxel of the view grid), metres."""
        return 2 * self.half_size / self.image_size

    def to_view(self, points: torch.Tensor) -> torch.Tensor:
        """``[..., P, 3]`` world points -> ``[..., V, P, 3]`` view coordinates (column, row in pixels; depth in [0, 1])."""
        c, f = self.center.to(points), self.frames.to(points)
        local = torch.einsum("vij,...pj->...vpi", f, points - c) / (2 * self.half_size) + 0.5
        return torch.cat([local[..., :2] * self.image_size, local[..., 2:]], -1)

    def point_to_pixel(self, points: torch.Tensor) -> torch.Tensor:
        """``[..., P, 3]`` -> ``[..., P, V, 2]`` continuous pixel coordinates (column, row) in every view."""
        return self.to_view(points)[..., :2].movedim(-3, -2)

    def triangulate(self, pixels: torch.Tensor) -> torch.Tensor:
        """World point from its pixels in every view, ``[..., V, 2]`` -> ``[..., 3]`` (least squares)."""
        f = self.frames.to(pixels)[:, :2]  # [V, 2, 3]: the two in-image directions of each view
        a = (pixels / self.image_size - 0.5) * (2 * self.half_size)  # [..., V, 2]
        AtA = torch.einsum("vki,vkj->ij", f, f)
        Atb = torch.einsum("vki,...vk->...i", f, a)
        return torch.linalg.solve(AtA, Atb.unsqueeze(-1)).squeeze(-1) + self.center.to(pixels)

    def render(self, points: torch.Tensor, colors: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Z-buffered splatting of a point cloud into every view.

        Args:
            points ``[B, N, 3]``, colors ``[B, N, 3]`` in [0, 1], mask ``[B, N]``.

        Returns:
            ``[B, V, 10, S, S]`` float: channels :data:`VIEW_CHANNELS`: RGB, depth (0 nearest, 1 farthest), the point's
            workspace coordinates in [-1, 1], the pixel location in [-1, 1] (RVT's extra channels) and occupancy. Empty
            pixels are 0 except the pixel-location channels.
        """
        B, N, _ = points.shape
        V, S = len(self.views), self.image_size
        if mask is None:
            mask = torch.ones((B, N), dtype=torch.bool, device=points.device)
        coords = self.to_view(points)  # [B, V, N, 3]
        col, row = coords[..., 0].floor().long(), coords[..., 1].floor().long()
        depth = coords[..., 2]
        inside = mask[:, None] & (col >= 0) & (col < S) & (row >= 0) & (row < S) & (depth >= 0) & (depth <= 1)
        winner, zbuf = _zbuffer(col, row, depth, inside, torch.arange(N, device=points.device).expand(B, V, N), S)
        winner = winner.reshape(B, V, S * S)
        occ = winner >= 0
        w = winner.clamp_min(0)
        feats = torch.cat([colors, (points - self.center.to(points)) / self.half_size], -1)  # [B, N, 6]
        gathered = feats[:, None].expand(B, V, N, 6).gather(2, w[..., None].expand(-1, -1, -1, 6))
        d = zbuf.reshape(B, V, S * S)
        out = torch.zeros((B, V, len(VIEW_CHANNELS), S * S), device=points.device)
        occf = occ.float()
        out[:, :, 0:3] = (gathered[..., 0:3] * occf[..., None]).transpose(-1, -2)
        out[:, :, 3] = torch.where(occ, d, torch.zeros_like(d))
        out[:, :, 4:7] = (gathered[..., 3:6] * occf[..., None]).transpose(-1, -2)
        lin = (torch.arange(S, device=points.device, dtype=torch.float32) + 0.5) / S * 2 - 1
        vv, uu = torch.meshgrid(lin, lin, indexing="ij")
        out[:, :, 7] = uu.reshape(-1)
        out[:, :, 8] = vv.reshape(-1)
        out[:, :, 9] = occf
        return out.reshape(B, V, len(VIEW_CHANNELS), S, S)

    def shift_views(self, views: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """Rendered views ``[B, V, 10, S, S]`` of a cloud, as they would be of the same cloud moved by ``shift``
        ``[B, 3]`` whole voxels (:attr:`pixel_size`) along the world axes.

        The views look along the world's axes, so a whole-voxel move shifts each view's pixels by whole pixels and its
        depth and coordinate channels by constants: the result is what :meth:`render` gives for the moved points
        wherever the cloud stays inside the cube. Near its faces it differs: nothing comes in from outside (those points
        were never rendered), and a pixel whose nearest point leaves the cube is left empty where :meth:`render` would
        show the point behind it.
        """
        if views.dim() != 5 or views.shape[2] != len(VIEW_CHANNELS) or views.shape[1] != len(self.views):
            raise ValueError(f"shift_views: views {tuple(views.shape)} are not [B, {len(self.views)}, "
                             f"{len(VIEW_CHANNELS)}, S, S] views of these {len(self.views)} orthographic views")
        B, V, C, S, _ = views.shape
        if shift.shape != (B, 3):
            raise ValueError(f"shift_views: shift must be [B, 3] = [{B}, 3] voxels, got {tuple(shift.shape)}")
        t = shift.to(views).round()
        local = torch.einsum("vij,bj->bvi", self.frames.to(views), t)  # [B, V, 3]: columns, rows, depth voxels
        grid = torch.arange(S, device=views.device)
        src_row = grid.view(1, 1, S, 1) - local[..., 1, None, None].long()  # [B, V, S, 1]
        src_col = grid.view(1, 1, 1, S) - local[..., 0, None, None].long()  # [B, V, 1, S]
        inside = (src_row >= 0) & (src_row < S) & (src_col >= 0) & (src_col < S)  # [B, V, S, S]
        flat = (src_row.clamp(0, S - 1) * S + src_col.clamp(0, S - 1)).reshape(B, V, 1, S * S)
        out = views.reshape(B, V, C, S * S).gather(-1, flat.expand(B, V, C, S * S)).reshape(B, V, C, S, S)
        occ = (out[:, :, 9] > 0.5) & inside
        depth = out[:, :, 3] + (local[..., 2] / S)[..., None, None]
        occ &= (depth >= 0) & (depth <= 1)
        coords = out[:, :, 4:7] + (2 * t / S)[:, None, :, None, None]  # (p - c) / half_size moves by 2 t / S
        occf = occ.float()
        out = torch.cat([out[:, :, 0:3] * occf[:, :, None], (depth * occf)[:, :, None], coords * occf[:, :, None],
                         views[:, :, 7:9], occf[:, :, None]], 2)
        return out

    def heatmaps_to_point(self, heatmaps: torch.Tensor) -> torch.Tensor:
        """The 3D point ``[B, 3]`` whose projections score best on per-view heatmaps ``[B, V, S, S]`` (non-negative:
        probabilities or softmaxed logits). Each candidate of a grid over the workspace (``max(8, S // 2)`` per axis) is
        scored by the sum over views of the log heatmap value at its projection; the best candidate is refined on a
        finer grid around it, then to sub-pixel: the heatmap's centre of mass in a 5 x 5 window around its projection in
        each view, triangulated."""
        B, S = heatmaps.shape[0], self.image_size
        eps, refine = 1e-12, 2
        logh = torch.log(heatmaps.clamp_min(0) + eps).reshape(B, len(self.views), -1)
        res = max(8, S // 2)

        def score(cands: torch.Tensor) -> torch.Tensor:  # cands [B, P, 3] -> [B, P]
            pix = self.to_view(cands)[..., :2].floor().long().clamp(0, S - 1)  # [B, V, P, 2]
            lin = pix[..., 1] * S + pix[..., 0]
            return logh.gather(2, lin).sum(1)

        lin = (torch.arange(res, dtype=torch.float32) + 0.5) / res * 2 - 1  # a regular grid over the cube
        grid = (torch.stack(torch.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3) * self.half_size
                + self.center).to(heatmaps)
        best = grid[score(grid.expand(B, -1, -1)).argmax(1)]  # [B, 3]
        step = 2 * self.half_size / res
        fine = torch.stack(torch.meshgrid(*[torch.linspace(-step, step, 9, device=heatmaps.device)] * 3,
                                          indexing="ij"), -1).reshape(-1, 3)
        cands = best[:, None] + fine[None]
        point = cands.gather(1, score(cands).argmax(1)[:, None, None].expand(-1, 1, 3)).squeeze(1)
        # sub-pixel: the heatmap's centre of mass in a small window around the projection, per view
        V = len(self.views)
        pix = self.to_view(point[:, None])[..., 0, :2].floor().long()  # [B, V, 2]
        off = torch.arange(-refine, refine + 1, device=heatmaps.device)
        cols = (pix[..., 0, None] + off).clamp(0, S - 1)  # [B, V, w]
        rows = (pix[..., 1, None] + off).clamp(0, S - 1)
        lin = rows[..., :, None] * S + cols[..., None, :]  # [B, V, w, w]
        w = heatmaps.clamp_min(0).reshape(B, V, -1).gather(2, lin.flatten(2)).reshape(lin.shape)
        w = w / w.sum((-1, -2), keepdim=True).clamp_min(eps)
        u = (w * (cols[..., None, :].float() + 0.5)).sum((-1, -2))
        v = (w * (rows[..., :, None].float() + 0.5)).sum((-1, -2))
        return self.triangulate(torch.stack([u, v], -1))

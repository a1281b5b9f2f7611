"""Samplers of ActAIM2's data collection, as torchrl policies (TensorDictModules writing key poses). None reads ground
truth: each sees only the observation (the fused point cloud)."""

from __future__ import annotations

import math
import os
import warnings
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase  # noqa: F401  (TensorDict: doctests)
from tensordict.nn import TensorDictModuleBase

from .. import keys
from ..envs.geometry import project_points
from ..envs.keypose import (
    CLOSED,
    NUM_STAGES,
    OPEN,
    look_rotation,
    matrix_to_quat,
    quat_to_matrix,
    random_unit_quaternions,
    slerp,
)
from ..envs.objects.loader import _axis_angle
from ..robot import SHOULDER
from .policies import approach_and_move, grasp_sequence


def clearance(points: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Distance from each of ``points`` ``[B, P, 3]`` to the nearest observed point of ``cloud`` ``[B, N, 3]``."""
    d = torch.cdist(points, cloud)
    if mask is not None:
        d = d.masked_fill(~mask[:, None, :], float("inf"))
    return d.min(-1).values


def behind_observed_surface(points: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor,
                            cam2world: torch.Tensor, *, margin: float = 0.02) -> torch.Tensor:
    """``[B, P]`` bool: whether each of ``points`` ``[B, P, 3]`` lies inside the observed geometry: behind the surface
    seen by every camera whose image it falls in (by more than ``margin``), and in at least one image.

    ``depth`` ``[B, V, H, W, 1]`` metres (0: no return), ``intrinsics`` ``[B, V, 3, 3]``, ``cam2world``
    ``[B, V, 4, 4]``. A point in front of any observed surface, or where a camera sees nothing, is outside."""
    B, V, H, W = depth.shape[:4]
    uvz = project_points(points[:, None].expand(B, V, *points.shape[1:]), intrinsics, cam2world)  # [B, V, P, 3]
    u, v, z = uvz[..., 0].floor().long(), uvz[..., 1].floor().long(), uvz[..., 2]
    in_img = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
    flat = depth.reshape(B, V, H * W)
    seen = flat.gather(2, (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)))  # [B, V, P]
    behind = in_img & (seen > 0) & (z > seen + margin)
    return ((behind | ~in_img).all(1)) & in_img.any(1)


class RandomSampler(TensorDictModuleBase):
    """ActAIM2's random sampling on the observed point cloud.

    p1 is a random point of the cloud, R0 a uniformly random rotation, p0 sits ``approach_distance`` behind p1 along
    R0's approach axis, and p2 is p1 moved by a random displacement inside the box. A draw whose p0 or p2 lies inside
    the observed geometry is drawn again. Sequence: ``{(p0,R0,open), (p1,R0,open), (p1,R0,closed), (p2,R0,closed)}``.
    Reads ``points`` and ``point_mask`` (and, when present, the depth, intrinsics and cam2world under
    ``occlusion_prefix``); writes ``action`` ``[B, 4, 8]``.

    Args:
        bounds: ``[2, 3]`` valid area for p1 and p2 (world, metres).
        approach_distance: |p0 - p1|.
        move_distance: ``(min, max)`` of |p2 - p1|.
        min_clearance: how far p0 and p2 must stay from the observed geometry.
        max_tries: draws per sample before keeping the best one.
        seed: the sampler's own generator.
        occlusion_prefix: where the cameras for the inside test are (None: no inside test).
        reach: reject draws with a key pose farther than this (metres) from ``shoulder`` (None: no reach test, the
            paper's sampler; the collection passes :data:`~actaim2.robot.REACH`).
        shoulder: world position of the arm's shoulder.
    """

    def __init__(self, bounds: torch.Tensor, *, approach_distance: float = 0.1,
                 move_distance: tuple[float, float] = (0.05, 0.25), min_clearance: float = 0.02,
                 max_tries: int = 32, seed: int | None = None, occlusion_prefix: str | None = keys.OBS_INIT,
                 reach: float | None = None, shoulder=SHOULDER):
        super().__init__()
        if reach is not None and reach <= 0:
            raise ValueError(f"reach must be a positive distance in metres or None, got {reach}")
        self.in_keys = [keys.POINTS, keys.POINT_MASK]
        self.occlusion_keys = None if occlusion_prefix is None else [
            (occlusion_prefix, k) for k in (keys.DEPTH, keys.INTRINSICS, keys.CAM2WORLD)]
        self.out_keys = [keys.ACTION]
        keys.assert_no_validation_keys(self.in_keys, owner="RandomSampler")
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.approach_distance, self.move_distance = approach_distance, move_distance
        self.min_clearance, self.max_tries = min_clearance, max_tries
        self.reach = None if reach is None else float(reach)
        self.register_buffer("shoulder", torch.as_tensor(shoulder, dtype=torch.float32))
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def within_reach(self, *points: torch.Tensor) -> torch.Tensor:
        """``[...]`` bool: every one of ``points`` (each ``[..., 3]``) lies within ``reach`` of the shoulder."""
        ok = torch.ones(points[0].shape[:-1], dtype=torch.bool, device=points[0].device)
        if self.reach is None:
            return ok
        for p in points:
            ok &= (p - self.shoulder.to(p)).norm(dim=-1) <= self.reach
        return ok

    def reseed(self, seed: int) -> None:
        """Restart the sampler's random draws (each collector worker takes its own seed)."""
        self.generator = torch.Generator().manual_seed(int(seed))

    def _draw(self, cloud: torch.Tensor, mask: torch.Tensor, T: int):
        B, N, _ = cloud.shape
        g = self.generator
        w = mask.float() + 1e-12
        idx = torch.multinomial(w.cpu(), T, replacement=True, generator=g).to(cloud.device)  # [B, T]
        p1 = cloud.gather(1, idx[..., None].expand(-1, -1, 3))
        q = random_unit_quaternions(B * T, generator=g).to(cloud.device).reshape(B, T, 4)
        p0, p2 = approach_and_move(p1, q, approach_distance=self.approach_distance, move_distance=self.move_distance,
                                   bounds=self.bounds, generator=g)
        return p0, p1, p2, q

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"RandomSampler needs {missing} (add a FusedPointCloud transform)")
        cloud, mask = tensordict.get(keys.POINTS), tensordict.get(keys.POINT_MASK)
        lead = cloud.shape[:-2]
        cloud, mask = cloud.reshape(-1, *cloud.shape[-2:]), mask.reshape(-1, mask.shape[-1])
        lo, hi = self.bounds[0].to(cloud), self.bounds[1].to(cloud)
        mask = mask & ((cloud >= lo) & (cloud <= hi)).all(-1)
        p0, p1, p2, q = self._draw(cloud, mask, self.max_tries)
        clear = torch.minimum(clearance(p0, cloud, mask), clearance(p2, cloud, mask))  # [B, T]
        inside_box = ((p0 >= lo) & (p0 <= hi)).all(-1)
        reachable = self.within_reach(p0, p1, p2)
        score = torch.where(inside_box, clear, clear - 1.0) - 3.0 * (~reachable).float()
        ok = (clear >= self.min_clearance) & inside_box & reachable
        cams = None if self.occlusion_keys is None else [tensordict.get(k, None) for k in self.occlusion_keys]
        if cams is not None and all(c is not None for c in cams):
            depth, intr, c2w = (c.reshape(-1, *c.shape[len(lead):]).to(cloud) for c in cams)
            T = p0.shape[1]
            hidden = behind_observed_surface(torch.cat([p0, p2], 1), depth, intr, c2w)
            hidden = hidden[:, :T] | hidden[:, T:]
            ok &= ~hidden
            score = torch.where(hidden, score - 2.0, score)
        # the first draw that passes, else the one with the most clearance
        pick = torch.where(ok.any(1), ok.float().argmax(1), score.argmax(1))
        sel = lambda x: x.gather(1, pick[:, None, None].expand(-1, 1, x.shape[-1])).squeeze(1)  # noqa: E731
        p0, p1, p2, q = sel(p0), sel(p1), sel(p2), sel(q)
        act = grasp_sequence(p0, p1, p2, q)
        tensordict.set(keys.ACTION, act.reshape(*lead, NUM_STAGES, 8))
        return tensordict


# --- heuristic grasp sampling ----------------------------------------------------------------

class AntipodalGraspProposer:
    """Antipodal grasps on a point segment: pairs of points whose normals face each other.

    ``propose(points [N, 3], normals [N, 3], approach_hint [3]) -> list of (centre, approach, finger, score)``, best
    first. The finger axis joins the two contacts; the approach is ``approach_hint`` made orthogonal to it. A pair
    scores by how antipodal its contact normals are and by how far its finger axis is from the approach hint.

    Args:
        max_width: the gripper's largest opening (Panda: 0.08 m).
        pairs: candidate pairs drawn per call.
        seed: for the pair draws.
    """

    def __init__(self, *, max_width: float = 0.075, min_width: float = 0.004, pairs: int = 2000, seed: int = 0):
        self.max_width, self.min_width, self.pairs = max_width, min_width, pairs
        self.rng = np.random.default_rng(seed)

    def propose(self, points, normals, approach_hint):
        n = len(points)
        if n < 2:
            return []
        i, j = self.rng.integers(0, n, self.pairs), self.rng.integers(0, n, self.pairs)
        d = points[j] - points[i]
        width = np.linalg.norm(d, axis=1)
        keep = (width > self.min_width) & (width < self.max_width)
        if not keep.any():
            return []
        i, j, d, width = i[keep], j[keep], d[keep], width[keep]
        u = d / width[:, None]
        # antipodal contact normals, the fingers across the approach (the gripper closes sideways, not along it)
        hint = np.asarray(approach_hint, dtype=np.float64)
        hint = hint / np.linalg.norm(hint)
        score = np.abs((normals[i] * u).sum(1)) * np.abs((normals[j] * u).sum(1)) * (1 - np.abs(u @ hint))
        out = []
        for k in np.argsort(-score)[:16]:
            a = hint - (hint @ u[k]) * u[k]
            if np.linalg.norm(a) < 1e-3:
                continue
            out.append(((points[i[k]] + points[j[k]]) / 2, a / np.linalg.norm(a), u[k], float(score[k])))
        return out


class HandleSegment(NamedTuple):
    """A handle-like segment found by :func:`handle_segments`.

    Attributes:
        indices: the segment's points (indices into the cloud).
        normal: ``[3]`` normal of the face it stands on, turned to the robot (up for a top).
        hinge: ``[3]`` unit vector, horizontal in the face, from a handle off-centre on a front towards the face's far
            vertical edge (a door's likely hinge); zeros for any other handle.
        lever: distance from the handle to that edge (0 when ``hinge`` is zeros).
    """

    indices: np.ndarray
    normal: np.ndarray
    hinge: np.ndarray
    lever: float


def _fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """The least-squares plane ``n @ x + d = 0`` through ``points`` ``[N, 3]`` (``n`` a unit vector)."""
    centroid = points.mean(0)
    n = np.linalg.svd(points - centroid, full_matrices=False)[2][-1]
    return n, -float(n @ centroid)


def _face(pts, members, n, d, view, min_extent: float, cell: float, min_fill: float):
    """The plane ``(n, d)`` through ``pts[members]`` as a face ``(n, d, u, v, (u0, u1, v0, v1))``, or None.

    ``n`` is turned up for a near-horizontal plane and towards ``view`` otherwise; ``u`` is horizontal in the face. None
    when the members are not a face: narrower than ``min_extent`` (a bar, a post), or filling less than ``min_fill`` of
    their bounding box in ``cell`` cells (coplanar pieces spread apart)."""
    n = np.asarray(n, dtype=np.float64)
    scale = np.linalg.norm(n)
    n, d = n / scale, float(d) / scale
    on = pts[members]
    flip = n[2] < 0 if abs(n[2]) > 0.7 else n @ (view - on.mean(0)) < 0
    if flip:
        n, d = -n, -d
    u = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    fu, fv = on @ u, on @ v
    if min(np.ptp(fu), np.ptp(fv)) < min_extent:
        return None
    cells = np.unique(np.c_[(fu - fu.min()) // cell, (fv - fv.min()) // cell], axis=0)
    box = (np.ptp(fu) // cell + 1) * (np.ptp(fv) // cell + 1)
    if len(cells) < min_fill * box:
        return None
    return n, d, u, v, (fu.min(), fu.max(), fv.min(), fv.max())


def _refit_piece(pts, candidates, members, *, plane_distance: float, eps: float, min_points: int, cell: float):
    """The largest connected piece of a plane's ``members``, refitted: the points of ``candidates`` within
    ``plane_distance`` of the piece's own plane and over its extent (plus ``cell``); None if the piece is too small to
    be a face."""
    import open3d as o3d

    labels = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[members])).cluster_dbscan(
        eps=eps, min_points=min_points))
    if not (labels >= 0).any():
        return None
    piece = members[labels == np.bincount(labels[labels >= 0]).argmax()]
    if len(piece) < 3 * min_points:
        return None
    n, d = _fit_plane(pts[piece])
    lo, hi = pts[piece].min(0) - cell, pts[piece].max(0) + cell
    on = pts[candidates]
    near = (np.abs(on @ n + d) <= plane_distance) & ((on >= lo) & (on <= hi)).all(1)
    return candidates[near] if near.sum() >= len(piece) else piece


def _covered(point: np.ndarray, planes: list) -> bool:
    """Whether a horizontal face of ``planes`` lies above ``point`` and over it."""
    for n, d, u, v, (u0, u1, v0, v1) in planes:
        if n[2] > 0.7 and point @ n + d < 0 and u0 <= point @ u <= u1 and v0 <= point @ v <= v1:
            return True
    return False


def handle_segments(points, *, plane_distance: float = 0.01, eps: float = 0.02, min_points: int = 10,
                    max_extent: float = 0.3, max_offset: float = 0.2, max_planes: int = 4, viewpoint=(0.0, 0.0, 0.6),
                    top_depth: float = 0.04, min_plane_extent: float = 0.08, off_centre: float = 0.25,
                    flat_patch: float = 0.015, face_cell: float = 0.02, min_face_fill: float = 0.4,
                    ransac_iterations: int = 200, seed: int | None = None) -> list[HandleSegment]:
    """Segments of a cloud that look like handles, knobs, levers or buttons, each with its supporting face.

    Up to ``max_planes`` planes (a cabinet's front, top and sides, a wall, a base) are fitted with RANSAC
    (``ransac_iterations`` each, at most ``2 * max_planes`` tries) and removed. A near-horizontal plane's normal is
    taken upwards (a top), any other's towards ``viewpoint``. A plane is a face unless it is narrower than
    ``min_plane_extent`` or fills less than ``min_face_fill`` of its bounding box in ``face_cell`` cells (coplanar
    pieces apart, such as a row of handles); a plane that is not a face is tried once more as its largest connected
    piece, refitted, else its points stay for the segments.

    DBSCAN splits the rest into segments. A segment is kept when it is small (extent below ``max_extent``), not a flat
    patch (spread by more than ``flat_patch`` in two directions and under a third of that in the third), and stands on
    the visible side of a face (median offset at most ``max_offset``) over its extent; it is paired with the nearest
    such face. A segment on a top under another top (a table's leg) is dropped; one on a top is cut to its upper
    ``top_depth``. A segment on a front off the face's centre by ``off_centre`` of its width gets the face's far edge as
    its likely hinge. ``seed`` seeds open3d's RANSAC (None: open3d's global stream)."""
    import open3d as o3d

    if seed is not None:
        o3d.utility.random.seed(int(seed))
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3 * min_points:
        return []
    view = np.asarray(viewpoint, dtype=np.float64)
    rest = np.flatnonzero(np.isfinite(pts).all(1))  # indices into ``points``; non-finite points never join
    planes = []
    pool = rest  # the points planes are fitted to: ``rest`` less the planes that were not faces
    for _ in range(2 * max_planes):
        if len(planes) == max_planes or len(pool) < 3 * min_points:
            break
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[pool]))
        plane, inl = pcd.segment_plane(plane_distance, 3, ransac_iterations)
        inl = np.asarray(inl)
        if len(inl) < max(3 * min_points, 0.03 * len(pts)):
            break
        members = pool[inl]
        face = _face(pts, members, np.asarray(plane[:3]), plane[3], view, min_plane_extent, face_cell, min_face_fill)
        if face is None:
            # the plane may run through several faces apart from each other (a small drawer front and the legs
            # beside it, each cut by a slightly tilted plane): its largest connected piece, refitted, may be a face
            piece = _refit_piece(pts, pool, members, plane_distance=plane_distance, eps=eps,
                                 min_points=min_points, cell=face_cell)
            if piece is not None:
                face = _face(pts, piece, *_fit_plane(pts[piece]), view, min_plane_extent, face_cell, min_face_fill)
            if face is None:
                # not a face (a row of handles, the tops of a row of drawers): its points stay for the segments
                pool = np.setdiff1d(pool, members)
                continue
            members = piece
        planes.append(face)
        rest, pool = np.setdiff1d(rest, members), np.setdiff1d(pool, members)
    if not planes or len(rest) < min_points:
        return []
    labels = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[rest])).cluster_dbscan(
        eps=eps, min_points=min_points))
    out = []
    for lab in sorted(set(labels.tolist()) - {-1}):
        idx = rest[labels == lab]
        seg = pts[idx]
        ext = np.sort(np.ptp(seg, axis=0))
        if ext[2] > max_extent:  # too big
            continue
        try:
            sd = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov((seg - seg.mean(0)).T)), 0.0))  # ascending
        except np.linalg.LinAlgError:  # LAPACK gave up on this segment's spread: not a shape to grasp
            continue
        if ext[0] < 0.003 or sd[0] < 0.001:
            continue  # a sliver of a surface, in any orientation
        if sd[1] > flat_patch and sd[0] < 0.35 * sd[1]:
            continue  # a flat patch (a piece of a face seen past an occluder), not a part standing out of one
        best = None
        c = seg.mean(0)
        for n, d, u, v, (u0, u1, v0, v1) in planes:
            offset = seg @ n + d
            over = u0 - 0.02 <= c @ u <= u1 + 0.02 and v0 - 0.02 <= c @ v <= v1 + 0.02
            med = float(np.median(offset))
            if over and med >= 0.003 and med <= max_offset and (best is None or med < best[0]):
                best = (med, n, offset, u, u0, u1, float(c @ u))
        if best is not None:
            _, n, offset, u, u0, u1, cu = best
            hinge, lever = np.zeros(3), 0.0
            if n[2] > 0.7:  # on a top, a gripper coming from above grasps the part's upper end
                if _covered(c, planes):
                    continue  # under another top (a table's leg under its top): out of a gripper's way
                idx = idx[offset >= offset.max() - top_depth]
            elif abs(cu - (u0 + u1) / 2) >= off_centre * (u1 - u0):
                far = u0 if cu > (u0 + u1) / 2 else u1
                hinge, lever = np.sign(far - cu) * u, abs(far - cu)
            out.append(HandleSegment(idx, n, hinge, float(lever)))
    return out


class GraspHeuristicSampler(RandomSampler):
    """ActAIM2's heuristic grasp sampling: grasp a handle- or button-like segment of the cloud.

    Crops the cloud to ``bounds``, finds handle-like segments (:func:`handle_segments`), proposes grasps with a
    pluggable ``proposer`` (default :class:`AntipodalGraspProposer`) and uses the best as p1 / R0; p0 and p2 are drawn
    as in :class:`RandomSampler`, which it falls back to when no segment is found.

    With probability ``along_normal`` the move p1 -> p2 follows the face the handle stands on: on a front, a pull or a
    push along its normal (up to 0.3 of the move sideways) for a centred handle; for an off-centre one (a door's, see
    :class:`HandleSegment`), a turn by an angle drawn in ``door_turn`` about the face's far edge, along the arc's chord,
    the hand turning with the door; on a top, a random direction over it (``along_normal=0``: the paper's p2).

    Args:
        bounds: as :class:`RandomSampler`.
        proposer: an object whose ``propose(points, normals, approach_hint)`` returns
            ``(centre, approach, finger, score)`` tuples, best first (:class:`AntipodalGraspProposer`); one with
            ``uses_scene = True`` also gets ``scene=`` (the cropped cloud ``[N, 3]``) and ``face=`` (the normal of the
            segment's face), as :class:`~actaim2.collectors.ContactGraspNetProposer`.
        top_k: the grasp is drawn among the proposer's ``top_k`` best.
        along_normal: share of moves drawn around the plane normal.
        move_distance: ``(min, max)`` of |p2 - p1|, longer than for random draws (a grasped part moves with the hand).
        viewpoint: where the robot works from; faces turned to it rank first.
        top_tilt: a part on a top is approached from the robot's side, tilted down by ``atan(top_tilt)``.
        side_reach: heights (world z) where the arm can approach horizontally; front handles outside them are skipped.
        door_turn: ``(min, max)`` angle (radians) an off-centre handle is turned about its likely hinge.
        max_door_move: longest such move (metres).
        top_roll: share of a top part's grasps turned a quarter about the approach (a finger above the part, one below).
        **kwargs: :class:`RandomSampler`'s options.
    """

    def __init__(self, bounds: torch.Tensor, *, proposer=None, top_k: int = 3, along_normal: float = 0.75,
                 viewpoint=(0.0, 0.0, 0.6), move_distance: tuple[float, float] = (0.15, 0.3),
                 top_tilt: float = 0.5, side_reach: tuple[float, float] = (0.48, 0.95),
                 door_turn: tuple[float, float] = (0.6, 1.0), max_door_move: float = 0.45,
                 top_roll: float = 0.5, **kwargs):
        super().__init__(bounds, move_distance=move_distance, **kwargs)
        self.proposer = proposer or AntipodalGraspProposer(seed=0 if self.generator is None else
                                                           int(torch.randint(0, 2**31, (1,), generator=self.generator)))
        self.top_k, self.along_normal, self.viewpoint = top_k, float(along_normal), tuple(viewpoint)
        self.top_tilt, self.side_reach = float(top_tilt), tuple(side_reach)
        self.door_turn, self.max_door_move = tuple(door_turn), float(max_door_move)
        if not 0.0 <= top_roll <= 1.0:
            raise ValueError(f"top_roll must lie in [0, 1], got {top_roll}")
        self.top_roll = float(top_roll)

    def reseed(self, seed: int) -> None:
        super().reseed(seed)
        if hasattr(self.proposer, "rng"):
            self.proposer.rng = np.random.default_rng(int(seed) + 1)

    def _grasp(self, cloud, mask):
        import open3d as o3d

        pts = cloud[mask].double().cpu().numpy()
        cands = []
        ransac_seed = int(torch.randint(0, 2**31 - 1, (1,), generator=self.generator))  # reproducible from our seed
        for idx, normal, hinge, lever in handle_segments(pts, viewpoint=self.viewpoint, seed=ransac_seed):
            seg = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[idx]))
            seg.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02, max_nn=20))
            # approach into the face the segment stands on; faces turned to the robot first
            centre = pts[idx].mean(0)
            to_view = np.asarray(self.viewpoint) - centre
            facing = max(0.0, float(normal @ to_view / np.linalg.norm(to_view)))
            if normal[2] > 0.7:
                # a part on a top (a lever, a knob): from above is out of the arm's reach past about 0.6 m
                h = centre - np.asarray(self.viewpoint)
                h[2] = 0.0
                hint = h / max(np.linalg.norm(h), 1e-6) - self.top_tilt * normal
            else:
                hint = -normal
                if not self.side_reach[0] <= centre[2] <= self.side_reach[1]:
                    continue  # the arm has no horizontal approach at this height: try another handle
            hint = hint / np.linalg.norm(hint)
            context = {"scene": pts, "face": normal} if getattr(self.proposer, "uses_scene", False) else {}
            cands += [(c[0], c[1], c[2], c[3] * (0.25 + 0.75 * facing), normal, hinge, lever)
                      for c in self.proposer.propose(pts[idx], np.asarray(seg.normals), hint, **context)]
        if self.reach is not None and cands:  # the grasp and its approach within the arm's reach, all at once
            p1 = torch.as_tensor(np.stack([c[0] for c in cands]), dtype=torch.float32)
            approach = torch.as_tensor(np.stack([c[1] for c in cands]), dtype=torch.float32)
            near = self.within_reach(p1, p1 - self.approach_distance * approach).tolist()
            cands = [c for c, ok in zip(cands, near, strict=True) if ok]
        if not cands:
            return None
        cands.sort(key=lambda c: -c[3])
        return cands[int(torch.randint(0, min(self.top_k, len(cands)), (1,), generator=self.generator))]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        super().forward(tensordict)  # the random draw: kept where no grasp is found, p2 reused otherwise
        cloud, mask = tensordict.get(keys.POINTS), tensordict.get(keys.POINT_MASK)
        act = tensordict.get(keys.ACTION)
        flat_act = act.reshape(-1, NUM_STAGES, 8).clone()
        flat_cloud, flat_mask = cloud.reshape(-1, *cloud.shape[-2:]), mask.reshape(-1, mask.shape[-1])
        lo, hi = self.bounds[0].to(cloud), self.bounds[1].to(cloud)
        grasped = torch.zeros(flat_act.shape[0], dtype=torch.bool, device=cloud.device)
        for b in range(flat_act.shape[0]):
            m = flat_mask[b] & ((flat_cloud[b] >= lo) & (flat_cloud[b] <= hi)).all(-1)
            g = self._grasp(flat_cloud[b], m)
            if g is None:
                continue
            centre, approach, finger, _, face, hinge, lever = g
            p1, a, f = (torch.as_tensor(x, dtype=torch.float32, device=cloud.device)
                        for x in (centre, approach, finger))
            gen = self.generator
            on_top = abs(float(face[2])) > 0.7  # the part stands on a top (a lever, a knob), not on a front
            if on_top and float(torch.rand((), generator=gen)) < self.top_roll:
                # gripped from above and below: the cloud shows only a part's upper side, so its antipodal pairs
                # all close sideways, and a lever that hinges up needs a finger under it to be lifted
                f = torch.linalg.cross(a, f)
                f = f / f.norm().clamp_min(1e-6)
            q = look_rotation(a, f)
            p0 = (p1 - self.approach_distance * a).clamp(lo, hi)
            move = flat_act[b, 3, :3] - flat_act[b, 1, :3]
            q_end = q
            if float(torch.rand((), generator=gen)) < self.along_normal:
                n = torch.as_tensor(face, dtype=torch.float32, device=cloud.device)
                side = torch.randn(3, generator=gen).to(a)
                side = side - (side @ n) * n
                side = side / side.norm().clamp_min(1e-6)
                if on_top:  # turn it, sideways over the top
                    move = side * move.norm()
                elif lever > 0:
                    # an off-centre handle, likely on a hinged door, turned about the face's far edge (see the
                    # class docstring): a pull and a push both bend towards the hinge
                    sign = 1.0 if float(torch.rand((), generator=gen)) < 0.5 else -1.0
                    lo_t, hi_t = self.door_turn
                    turn = lo_t + (hi_t - lo_t) * float(torch.rand((), generator=gen))
                    length = min(2 * lever * math.sin(turn / 2), self.max_door_move)
                    turn = 2 * math.asin(length / (2 * lever))
                    h = torch.as_tensor(hinge, dtype=torch.float32, device=cloud.device)
                    along_axis = torch.linalg.cross(n, h)  # the hinge's axis: no change of radius
                    d = (sign * math.cos(turn / 2) * n + math.sin(turn / 2) * h
                         + 0.1 * float(2 * torch.rand((), generator=gen) - 1) * along_axis)
                    move = d / d.norm() * length
                    # the hand turns with the door (slerped along the move)
                    R = torch.as_tensor(_axis_angle(along_axis.cpu().numpy(), sign * turn)).to(a)
                    q_end = look_rotation(R @ a, R @ f)
                else:  # a centred handle (a drawer's): pull or push along the normal, a little sideways
                    sign = 1.0 if float(torch.rand((), generator=gen)) < 0.5 else -1.0
                    d = sign * n + 0.3 * float(torch.rand((), generator=gen)) * side
                    move = d / d.norm() * move.norm()
            p2 = (p1 + move).clamp(lo, hi)
            kept = 1.0
            for frac in (0.75, 0.5, 0.25):  # a move out of reach is shortened, if that brings it in
                if bool(self.within_reach(p2)):
                    break
                p2, kept = (p1 + frac * move).clamp(lo, hi), frac
            if kept < 1.0:  # so is the hand's turn
                q_end = slerp(q, q_end, torch.tensor(kept))
            flat_act[b, :, :3] = torch.stack([p0, p1, p1, p2])
            flat_act[b, :3, 3:7] = q
            flat_act[b, 3, 3:7] = q_end
            grasped[b] = True
        tensordict.set(keys.ACTION, flat_act.reshape(act.shape))
        tensordict.set(keys.SAMPLER_GRASP_FOUND, grasped.reshape(act.shape[:-2]))
        return tensordict


# --- GMM adaptive sampling -------------------------------------------------------------------

class GMMAdaptiveSampler(TensorDictModuleBase):
    """ActAIM2's adaptive sampling: cluster the successes' task embeddings, then sample actions per cluster.

    :meth:`fit` fits a K-component Gaussian mixture to the successes' task embeddings (reduced by PCA), and one to each
    cluster's actions. ``forward`` draws from the clusters in turn, puts each draw back on the samplers' key-pose
    structure (stage 1's grasp point closed on at stage 2, its rotation for stages 0-2) and writes its ``cluster``.

    A share ``reverse_share`` of the draws goes beyond the paper: it reverses the drawn move (:func:`reverse_move`), and
    the hand's turn over it, to try the opposite direction of a mode already found (every object starts half-open). Such
    draws are flagged in ``("sampler", "reversed")``. The fitted mixtures live in fixed-size buffers, so a collector
    worker's copy sees a refit once they are shared (``share_memory()``).

    Args:
        bounds: ``[2, 3]`` box the sampled positions are clipped to.
        num_clusters: K of the embedding mixture.
        action_components: components of each cluster's action mixture (at most the cluster's size).
        pca_dim: embedding dimensions kept before clustering.
        reverse_share: share of draws whose move is reversed (0 keeps the paper's sampler).
        std_floor: the least standard deviation of an action dimension (a lone success is drawn with this spread).
        seed: for the mixtures and the draws.

    Examples:
        >>> s = GMMAdaptiveSampler(torch.tensor([[0.0, -1, 0], [1.0, 1, 1]]), num_clusters=2)
        >>> z = torch.cat([torch.zeros(5, 3), torch.ones(5, 3)]) + 0.01 * torch.randn(10, 3)
        >>> a = torch.rand(10, 4, 8)
        >>> s.fit(z, a).unique().numel(), s.fitted_clusters
        (2, 2)
        >>> s(TensorDict({}, [4]))["cluster"].tolist()
        [0, 1, 0, 1]
    """

    def __init__(self, bounds: torch.Tensor, *, num_clusters: int = 8, action_components: int = 8,
                 pca_dim: int = 16, reverse_share: float = 0.25, std_floor: float = 0.003, seed: int = 0):
        super().__init__()
        if not 0.0 <= reverse_share <= 1.0:
            raise ValueError(f"reverse_share must lie in [0, 1], got {reverse_share}")
        self.in_keys = []
        self.out_keys = [keys.ACTION, keys.CLUSTER, keys.SAMPLER_REVERSED]
        self.reverse_share, self.std_floor = float(reverse_share), float(std_floor)
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.num_clusters, self.action_components, self.pca_dim = num_clusters, action_components, pca_dim
        K, C, D = num_clusters, action_components, NUM_STAGES * 8
        self.register_buffer("means", torch.zeros(K, C, D))
        self.register_buffer("stds", torch.ones(K, C, D))
        self.register_buffer("log_weights", torch.full((K, C), -float("inf")))
        self.register_buffer("active", torch.zeros(K, dtype=torch.bool))
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """Restart the sampler's random draws (each collector worker takes its own seed)."""
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self._next = self.seed % self.num_clusters

    @torch.no_grad()
    def fit(self, embeddings: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Fit on successes: ``embeddings [M, ...]``, ``actions [M, 4, 8]``; returns each one's cluster ``[M]``."""
        from sklearn.decomposition import PCA
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.mixture import GaussianMixture

        X = embeddings.reshape(embeddings.shape[0], -1).double().cpu().numpy()
        M = X.shape[0]
        if M < 2:
            raise ValueError(f"GMMAdaptiveSampler.fit needs at least 2 successful trajectories, got {M}")
        if actions.shape[0] != M:
            raise ValueError(f"{M} embeddings but {actions.shape[0]} actions")
        warnings.filterwarnings("ignore", category=ConvergenceWarning)  # tiny clusters converge loosely
        K = min(self.num_clusters, M)
        Z = PCA(min(self.pca_dim, M, X.shape[1]), random_state=self.seed).fit_transform(X)
        labels = GaussianMixture(K, covariance_type="diag", random_state=self.seed, reg_covar=1e-6).fit_predict(Z)
        A = actions.reshape(M, -1).double().cpu().numpy()
        means, stds = torch.zeros_like(self.means), torch.ones_like(self.stds)
        logw, active = torch.full_like(self.log_weights, -float("inf")), torch.zeros_like(self.active)
        remap = {}
        for k in np.unique(labels):
            Ak = A[labels == k]
            slot = len(remap)
            remap[int(k)] = slot
            if len(Ak) == 1:  # a single success: a tight Gaussian around it
                means[slot, 0] = torch.as_tensor(Ak[0], dtype=torch.float32)
                stds[slot, 0] = self.std_floor
                logw[slot, 0] = 0.0
            else:
                comps = min(self.action_components, len(Ak))
                g = GaussianMixture(comps, covariance_type="diag", random_state=self.seed,
                                    reg_covar=self.std_floor**2).fit(Ak)
                means[slot, :comps] = torch.as_tensor(g.means_, dtype=torch.float32)
                stds[slot, :comps] = torch.as_tensor(np.sqrt(g.covariances_), dtype=torch.float32)
                logw[slot, :comps] = torch.as_tensor(np.log(g.weights_), dtype=torch.float32)
            active[slot] = True
        # in place, so shared copies (collector workers) see the refit
        self.means.copy_(means)
        self.stds.copy_(stds)
        self.log_weights.copy_(logw)
        self.active.copy_(active)
        return torch.as_tensor([remap[int(k)] for k in labels])

    @property
    def fitted_clusters(self) -> int:
        return int(self.active.sum())

    @torch.no_grad()
    def sample(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``n`` actions ``[n, 4, 8]``, their clusters ``[n]`` (taken in turn) and which are reversed ``[n]``."""
        K = self.fitted_clusters
        if K == 0:
            raise RuntimeError("GMMAdaptiveSampler: call fit() on successful trajectories first")
        g = self.generator
        clusters = (torch.arange(n) + self._next) % K
        self._next = (self._next + n) % K
        comp = torch.multinomial(self.log_weights[clusters].exp(), 1, generator=g).squeeze(-1)
        mu, sd = self.means[clusters, comp], self.stds[clusters, comp]
        act = (mu + sd * torch.randn(mu.shape, generator=g)).reshape(n, NUM_STAGES, 8)
        # back onto the samplers' key-pose structure (see the class docstring); the last stage keeps its own
        act[:, 2, :3] = act[:, 1, :3]
        act[:, :3, 3:7] = act[:, 1:2, 3:7]
        reversed_ = torch.rand(n, generator=g) < self.reverse_share
        if reversed_.any():
            p0, p1, p3 = act[reversed_, 0, :3], act[reversed_, 1, :3], act[reversed_, 3, :3]
            act[reversed_, 3, :3] = p1 + reverse_move(p3 - p1, p1 - p0)
        lo, hi = self.bounds[0].cpu(), self.bounds[1].cpu()
        act[..., :3] = act[..., :3].clamp(lo, hi)
        q = act[..., 3:7]
        act[..., 3:7] = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        if reversed_.any():  # the hand's turn over the move is undone the other way (a door turned back)
            R1, R3 = quat_to_matrix(act[reversed_, 1, 3:7]), quat_to_matrix(act[reversed_, 3, 3:7])
            act[reversed_, 3, 3:7] = matrix_to_quat(R1 @ R3.transpose(-1, -2) @ R1)
        act[..., 7] = torch.tensor([OPEN, OPEN, CLOSED, CLOSED])
        return act, clusters, reversed_

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        act, clusters, reversed_ = self.sample(int(torch.Size(shape).numel()))
        device = tensordict.device or "cpu"
        tensordict.set(keys.ACTION, act.reshape(*shape, NUM_STAGES, 8).to(device))
        tensordict.set(keys.CLUSTER, clusters.reshape(shape).to(device))
        tensordict.set(keys.SAMPLER_REVERSED, reversed_.reshape(shape).to(device))
        return tensordict


def reverse_move(move: torch.Tensor, approach: torch.Tensor, *, along: float = 0.5) -> torch.Tensor:
    """The opposite of a manipulation move ``[..., 3]`` made after approaching along ``approach`` ``[..., 3]``.

    A move whose component along the approach is at least ``along`` of its length (a pull or a push) has that component
    reflected and keeps the rest; any other move is negated.

    Examples:
        >>> reverse_move(torch.tensor([-0.2, 0.05, 0.0]), torch.tensor([1.0, 0, 0])).tolist()
        [0.20000000298023224, 0.05000000074505806, 0.0]
        >>> reverse_move(torch.tensor([0.0, 0.1, 0.0]), torch.tensor([1.0, 0, 0])).tolist()
        [-0.0, -0.10000000149011612, -0.0]
    """
    a = approach / approach.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    along_a = (move * a).sum(-1, keepdim=True)
    push_pull = along_a.abs() >= along * move.norm(dim=-1, keepdim=True)
    return torch.where(push_pull, move - 2 * along_a * a, -move)


class MixedSampler(TensorDictModuleBase):
    """Draw each sample from one of several samplers, with given probabilities (the loop's sampler mix).

    Writes the chosen sampler's ``action``, ``("sampler", "id")`` (an index into :data:`actaim2.keys.SAMPLER_NAMES`),
    ``cluster`` (-1 unless the GMM sampler drew it) and ``("sampler", "reversed")`` (False unless a GMM draw reversed
    its move). The mix is a buffer: worker copies follow :meth:`set_mix` once it is shared (``share_memory()``).

    Args:
        samplers: ``{name: sampler}`` with names from :data:`~actaim2.keys.SAMPLER_NAMES`.
        mix: ``{name: probability}`` (normalised; names absent get 0).
        seed: for the choice of sampler.
    """

    def __init__(self, samplers: dict, mix: dict | None = None, *, seed: int = 0):
        super().__init__()
        unknown = set(samplers) - set(keys.SAMPLER_NAMES)
        if unknown:
            raise ValueError(f"unknown sampler names {sorted(unknown)}; use {keys.SAMPLER_NAMES}")
        self.samplers = torch.nn.ModuleDict(samplers)
        self.in_keys = sorted({k for s in samplers.values() for k in s.in_keys}, key=str)
        self.out_keys = [keys.ACTION, keys.SAMPLER_ID, keys.CLUSTER, keys.SAMPLER_REVERSED]
        keys.assert_no_validation_keys(self.in_keys, owner="MixedSampler")
        self.register_buffer("mix", torch.zeros(len(keys.SAMPLER_NAMES)))
        self.set_mix(mix or {name: 1.0 for name in samplers})
        self.reseed(seed)

    def set_mix(self, mix: dict) -> None:
        """Set the sampler probabilities in place (``{name: weight}``)."""
        w = torch.zeros(len(keys.SAMPLER_NAMES))
        for name, p in mix.items():
            if name not in self.samplers and p > 0:
                raise ValueError(f"mix names sampler {name!r}, which this MixedSampler does not have")
            w[keys.SAMPLER_NAMES.index(name)] = float(p)
        if w.sum() <= 0:
            raise ValueError(f"the sampler mix {mix} has no positive weight")
        self.mix.copy_(w / w.sum())

    def reseed(self, seed: int) -> None:
        """Restart the random streams of this sampler and of the samplers it mixes."""
        self.seed = int(seed)
        self._pid = os.getpid()
        self.generator = torch.Generator().manual_seed(self.seed)
        for i, s in enumerate(self.samplers.values()):
            if hasattr(s, "reseed"):
                s.reseed(self.seed * 7919 + i)

    def _own_streams(self) -> None:
        # a copy in another process (a collector worker) takes streams of its own: copies that shared one
        # generator state would draw the same key poses
        if self._pid != os.getpid():
            self.reseed(self.seed + os.getpid())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._own_streams()
        shape = tensordict.batch_size
        flat = tensordict.reshape(-1)
        n = flat.shape[0]
        choice = torch.multinomial(self.mix, n, replacement=True, generator=self.generator)
        act = torch.zeros(n, NUM_STAGES, 8)
        cluster, reversed_ = torch.full((n,), -1, dtype=torch.long), torch.zeros(n, dtype=torch.bool)
        for name, sampler in self.samplers.items():
            sid = keys.SAMPLER_NAMES.index(name)
            sel = (choice == sid).nonzero().squeeze(-1)
            if len(sel) == 0:
                continue
            sub = sampler(flat[sel].clone(False))
            act[sel] = sub.get(keys.ACTION).reshape(len(sel), NUM_STAGES, 8).cpu()
            # only what this sampler writes: the input may carry the previous frame's labels
            if keys.CLUSTER in sampler.out_keys:
                cluster[sel] = sub.get(keys.CLUSTER).reshape(-1).cpu()
            if keys.SAMPLER_REVERSED in sampler.out_keys:
                reversed_[sel] = sub.get(keys.SAMPLER_REVERSED).reshape(-1).cpu()
        device = tensordict.device or "cpu"
        tensordict.set(keys.ACTION, act.reshape(*shape, NUM_STAGES, 8).to(device))
        tensordict.set(keys.SAMPLER_ID, choice.reshape(shape).to(device))
        tensordict.set(keys.CLUSTER, cluster.reshape(shape).to(device))
        tensordict.set(keys.SAMPLER_REVERSED, reversed_.reshape(shape).to(device))
        return tensordict

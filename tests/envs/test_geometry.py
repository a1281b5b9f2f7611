"""Multi-view geometry on synthetic scenes with known answers."""

import math

import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.envs.geometry import (
    OrthoViews,
    backproject_depth,
    fuse_point_cloud,
    project_points,
    sample_valid,
    voxel_downsample,
)
from actaim2.envs.transforms import FusedPointCloud, OrthographicViews


def look_at_cv(eye, target):
    """cam2world (OpenCV: x right, y down, z forward) of a camera at eye looking at target."""
    eye, target = torch.tensor(eye, dtype=torch.float64), torch.tensor(target, dtype=torch.float64)
    z = target - eye
    z = z / z.norm()
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    x = torch.linalg.cross(z, up)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T.float()


def intrinsics(size, fov=1.0):
    f = size / 2 / math.tan(fov / 2)
    return torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])


def ray_cast_plane(K, c2w, size, plane_z=0.0):
    """Exact depth image of the plane z = plane_z seen through pixel centres."""
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64), indexing="ij")
    K, c2w = K.double(), c2w.double()
    d_cam = torch.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
    d_world = d_cam @ c2w[:3, :3].T
    t = (plane_z - c2w[2, 3]) / d_world[..., 2]  # the depth along the optical axis, since d_cam.z = 1
    return torch.where(t > 0, t, torch.zeros_like(t)).float()[..., None]


def test_backprojection_lands_within_a_millimetre():
    size = 64
    K, c2w = intrinsics(size), look_at_cv([-0.8, -0.6, 1.0], [0.3, 0.2, 0.0])
    depth = ray_cast_plane(K, c2w, size)
    depth_mm = (depth * 1000).round() / 1000  # ManiSkill's int16 millimetres
    pts = backproject_depth(depth_mm, K, c2w)
    valid = depth[..., 0] > 0
    err = pts[valid][:, 2].abs()
    assert err.max() < 1e-3
    # without the pixel-centre offset the error is centimetres
    shifted = backproject_depth(depth_mm, K + torch.tensor([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]), c2w)
    assert shifted[valid][:, 2].abs().max() > 5e-3


def test_project_inverts_backproject():
    size = 32
    K, c2w = intrinsics(size), look_at_cv([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    depth = torch.rand(size, size, 1) + 0.5
    pts = backproject_depth(depth, K, c2w).reshape(-1, 3)
    uvz = project_points(pts, K, c2w)
    v, u = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    assert torch.allclose(uvz[:, 0], u.reshape(-1).float() + 0.5, atol=1e-3)
    assert torch.allclose(uvz[:, 2], depth.reshape(-1), atol=1e-4)


def test_batched_backprojection_matches_single():
    K = intrinsics(16).expand(2, 3, 3, 3)
    c2w = torch.stack([torch.stack([look_at_cv([1.0 + i, j, 1.0], [0, 0, 0]) for j in range(3)]) for i in range(2)])
    depth = torch.rand(2, 3, 16, 16, 1) + 0.5
    batched = backproject_depth(depth, K, c2w)
    single = backproject_depth(depth[1, 2], K[1, 2], c2w[1, 2])
    assert torch.allclose(batched[1, 2], single, atol=1e-5)


def cube_cloud(center, side, n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=g) - 0.5
    face = torch.randint(0, 3, (n,), generator=g)
    sign = torch.randint(0, 2, (n,), generator=g).float() * 2 - 1
    p[torch.arange(n), face] = 0.5 * sign
    return p * side + torch.tensor(center)


def test_cube_appears_at_the_right_pixels_in_all_five_views():
    ov = OrthoViews(center=torch.tensor([0.6, 0.0, 0.5]), half_size=0.4, image_size=64)
    center, side = [0.7, -0.1, 0.4], 0.1
    pts = cube_cloud(center, side)
    views = ov.render(pts[None], torch.ones_like(pts)[None] * 0.5)
    occ = views[0, :, 9] > 0
    corners = torch.tensor([[center[0] + sx * side / 2, center[1] + sy * side / 2, center[2] + sz * side / 2]
                            for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    pix = ov.point_to_pixel(corners)  # [8, V, 2]
    for v, name in enumerate(ov.views):
        rows, cols = occ[v].nonzero(as_tuple=True)
        lo, hi = pix[:, v].min(0).values, pix[:, v].max(0).values
        assert abs(cols.min() - lo[0]) <= 1 and abs(cols.max() + 1 - hi[0]) <= 1, name
        assert abs(rows.min() - lo[1]) <= 1 and abs(rows.max() + 1 - hi[1]) <= 1, name
        assert occ[v].sum() < 0.1 * 64 * 64, name  # nothing else is drawn
    # the top view looks down: the cube is drawn with its top face (depth of z = 0.45)
    top = ov.views.index("top")
    d = views[0, top, 3][occ[top]]
    expected = ov.to_view(torch.tensor([[0.7, -0.1, 0.45]]))[top, 0, 2]
    assert (d - expected).abs().median() < 0.01


def test_zbuffer_keeps_the_nearest_point():
    ov = OrthoViews(center=torch.zeros(3), half_size=1.0, image_size=8, views=("top", "front"))
    pts = torch.tensor([[[0.1, 0.1, 0.5], [0.1, 0.1, -0.5]]])
    cols = torch.tensor([[[1.0, 0, 0], [0, 0, 1.0]]])
    out = ov.render(pts, cols)
    top = out[0, 0]
    r, c = (top[9] > 0).nonzero(as_tuple=True)
    assert len(r) == 1 and top[0, r, c] == 1.0 and top[2, r, c] == 0.0  # the higher (red) point wins


def test_round_trip_3d_pixel_3d_within_half_a_voxel():
    ov = OrthoViews(center=torch.tensor([0.6, 0.0, 0.5]), half_size=0.5, image_size=64)
    pts = (torch.rand(500, 3) - 0.5) * 0.98 + ov.center
    pix = ov.point_to_pixel(pts)
    centres = pix.floor() + 0.5  # the pixel each point falls in
    back = ov.triangulate(centres)
    assert ((back - pts).abs() <= 0.5 * ov.pixel_size + 1e-6).all()


def test_heatmaps_to_point_recovers_a_known_point():
    ov = OrthoViews(center=torch.tensor([0.6, 0.0, 0.5]), half_size=0.5, image_size=48)
    target = torch.tensor([[0.73, -0.12, 0.41], [0.5, 0.2, 0.6]])
    pix = ov.point_to_pixel(target)  # [2, V, 2]
    S = ov.image_size
    yy, xx = torch.meshgrid(torch.arange(S) + 0.5, torch.arange(S) + 0.5, indexing="ij")
    d2 = (xx - pix[..., 0, None, None]) ** 2 + (yy - pix[..., 1, None, None]) ** 2
    heat = torch.softmax((-d2 / (2 * 1.5**2)).reshape(2, 5, -1), -1).reshape(2, 5, S, S)
    est = ov.heatmaps_to_point(heat)
    assert ((est - target).norm(dim=-1) < ov.pixel_size).all()


def test_voxel_downsample_averages_each_voxel():
    pts = torch.tensor([[[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.5, 0.5, 0.5]]])
    col = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    p, c, v = voxel_downsample(pts, col, torch.ones(1, 3, dtype=torch.bool), 0.01, origin=torch.zeros(3))
    assert v.sum() == 2
    assert torch.allclose(p[0, 0], torch.tensor([0.002, 0.002, 0.002]))
    assert torch.allclose(c[0, 0], torch.tensor([0.5, 0.5, 0.0]))


def test_sample_valid_prefers_valid_and_repeats_when_short():
    mask = torch.tensor([[True, False, True, False], [False, False, False, True]])
    idx, has = sample_valid(mask, 3, generator=torch.Generator().manual_seed(0))
    assert has.all()
    assert set(idx[0].tolist()) == {0, 2} and set(idx[1].tolist()) == {3}


def synthetic_obs(batch=(2,), size=32, views=3):
    K = intrinsics(size).expand(*batch, views, 3, 3).clone()
    eyes = [[-1.0, -0.5, 1.0], [-1.0, 0.5, 1.0], [0.3, 0.0, 1.8]]
    c2w = torch.stack([look_at_cv(eyes[i % 3], [0.4, 0.0, 0.0]) for i in range(views)]).expand(*batch, views, 4, 4).clone()
    depth = torch.stack([ray_cast_plane(K.reshape(-1, 3, 3)[i], c2w.reshape(-1, 4, 4)[i], size)
                         for i in range(K.reshape(-1, 3, 3).shape[0])]).reshape(*batch, views, size, size, 1)
    rgb = torch.randint(0, 255, (*batch, views, size, size, 3), dtype=torch.uint8)
    return TensorDict({keys.RGB: rgb, keys.DEPTH: depth, keys.INTRINSICS: K, keys.CAM2WORLD: c2w}, batch_size=batch)


def test_fuse_respects_bounds_and_size():
    td = synthetic_obs()
    bounds = torch.tensor([[0.0, -0.5, -0.1], [0.8, 0.5, 0.1]])
    pts, col, mask = fuse_point_cloud(td[keys.RGB], td[keys.DEPTH], td[keys.INTRINSICS], td[keys.CAM2WORLD],
                                      num_points=1000, bounds=bounds, voxel_size=0.01)
    assert pts.shape == (2, 1000, 3) and mask.all()
    assert ((pts >= bounds[0] - 1e-6) & (pts <= bounds[1] + 1e-6)).all()
    assert pts[..., 2].abs().max() < 2e-3  # all on the plane
    assert (col >= 0).all() and (col <= 1).all()


def test_transforms_work_offline_on_stored_batches():
    td = synthetic_obs(batch=(2, 3))  # e.g. a replay-buffer sample of trajectories
    bounds = torch.tensor([[-0.2, -0.6, -0.1], [1.0, 0.6, 0.5]])
    fuse = FusedPointCloud(num_points=512, bounds=bounds)
    ortho = OrthographicViews(bounds=bounds, image_size=32)
    out = ortho(fuse(td))
    assert out[keys.POINTS].shape == (2, 3, 512, 3)
    assert out[keys.ORTHO_VIEWS].shape == (2, 3, 5, 10, 32, 32)
    assert (out[keys.ORTHO_VIEWS][:, :, :, 9].sum((-1, -2)) > 0).all()


def test_missing_key_is_named():
    td = synthetic_obs().exclude(keys.DEPTH)
    with pytest.raises(KeyError, match=r"FusedPointCloud needs the keys \['depth'\]"):
        FusedPointCloud(num_points=16)(td)
    with pytest.raises(ValueError, match="needs either views= or bounds="):
        OrthographicViews()


def _cloud(batch=2, n=3000, seed=0, spread=0.5):
    ov = OrthoViews(torch.tensor([0.7, 0.0, 0.6]), 0.5, 32)
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(batch, n, 3, generator=g) - 0.5) * spread + ov.center
    return ov, pts, torch.rand(batch, n, 3, generator=g)


def _share_on_occupied(ov, views, positions):
    """The share of (sample, view) pairs whose key pose ``positions`` ``[B, 3]`` falls on an occupied pixel of its
    sample's ``views``."""
    B = positions.shape[0]
    pix = ov.point_to_pixel(positions[:, None])[:, 0].floor().long().clamp(0, ov.image_size - 1)  # [B, V, 2]
    occ = views[:, :, 9]
    return occ[torch.arange(B)[:, None], torch.arange(len(ov.views))[None], pix[..., 1], pix[..., 0]].float().mean()


def test_shift_views_matches_rendering_the_moved_cloud():
    ov, pts, col = _cloud()
    shift = torch.tensor([[2.0, -3.0, 1.0], [0.0, 4.0, -2.0]])
    moved = ov.render(pts + shift[:, None] * ov.pixel_size, col)
    assert torch.allclose(ov.shift_views(ov.render(pts, col), shift), moved, atol=1e-5)
    assert torch.equal(ov.shift_views(ov.render(pts, col), torch.zeros(2, 3)), ov.render(pts, col))
    # a cloud filling the cube: what moves out leaves its pixels empty, nothing comes in
    ov, pts, col = _cloud(batch=1, spread=0.999)
    up = torch.tensor([[0.0, 0.0, 5.0]])
    out, truth = ov.shift_views(ov.render(pts, col), up), ov.render(pts + up * ov.pixel_size, col)
    front = ov.views.index("front")  # rows run down -z: nothing comes up into the bottom 5 rows
    assert out[0, front, 9, -5:].sum() == 0 and out[0, front, 9, :-5].mean() > 0.5
    top = ov.views.index("top")  # looks down -z: the top 5 layers leave through its near face, their pixels empty
    occupied = out[0, top, 9] > 0
    assert (out[0, top, 3][occupied] >= 0).all() and occupied.float().mean() < truth[0, top, 9].mean() - 0.1
    assert torch.allclose(out[0, top][:, occupied], truth[0, top][:, occupied], atol=1e-5)
    with pytest.raises(ValueError, match=r"shift must be \[B, 3\]"):
        ov.shift_views(ov.render(pts, col), torch.zeros(3))
    with pytest.raises(ValueError, match="are not"):
        ov.shift_views(torch.zeros(1, 5, 4, 32, 32), torch.zeros(1, 3))


def test_random_view_shift_moves_views_and_key_pose_together():
    from actaim2.envs.transforms import RandomViewShift

    ov, pts, col = _cloud(batch=64, n=500, spread=0.3)
    target = pts[:, 0].clone()  # each key pose on a point of its own scene
    action = torch.cat([target, torch.tensor([1.0, 0, 0, 0, 1]).expand(64, 5)], -1)
    td = TensorDict({keys.ORTHO_VIEWS: ov.render(pts, col), keys.ACTION: action}, [64])
    out = RandomViewShift(ov, max_shift=3, seed=0)(td.clone())
    move = (out[keys.ACTION][:, :3] - action[:, :3]) / ov.pixel_size
    assert torch.allclose(move, move.round(), atol=1e-4) and move.abs().max() <= 3 + 1e-4
    assert (move.abs().sum(-1) > 0.5).float().mean() > 0.8  # most samples moved
    assert torch.equal(out[keys.ACTION][:, 3:], action[:, 3:])
    assert torch.allclose(out[keys.ORTHO_VIEWS], ov.shift_views(td[keys.ORTHO_VIEWS], move.round()), atol=1e-6)
    # the moved key pose still lands on the occupied pixel of its point in every view
    # a nearer point may hide it in a view or two
    assert _share_on_occupied(ov, out[keys.ORTHO_VIEWS], out[keys.ACTION][:, :3]) > 0.9
    # a key pose one voxel inside the cube's face cannot move out through it; max_shift=0 passes samples as they are
    edge = action.clone()
    edge[:, 0] = ov.center[0] + ov.half_size - ov.pixel_size
    moved = RandomViewShift(ov, max_shift=3, seed=1)(TensorDict({keys.ORTHO_VIEWS: td[keys.ORTHO_VIEWS],
                                                                  keys.ACTION: edge}, [64]))
    assert (moved[keys.ACTION][:, 0] <= ov.center[0] + ov.half_size - ov.pixel_size + 1e-5).all()
    same = RandomViewShift(ov, max_shift=0)(td.clone())
    assert torch.equal(same[keys.ACTION], action) and torch.equal(same[keys.ORTHO_VIEWS], td[keys.ORTHO_VIEWS])
    with pytest.raises(ValueError, match="whole number of voxels"):
        RandomViewShift(ov, max_shift=-1)
    with pytest.raises(KeyError, match="RandomViewShift needs"):
        RandomViewShift(ov)(td.exclude(keys.ACTION))

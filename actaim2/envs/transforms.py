"""torchrl transforms that turn multi-view RGB-D into a fused point cloud and RVT's orthographic views.

Both work inside a :class:`~torchrl.envs.TransformedEnv` (``_call`` on steps,
``_reset`` on resets, specs through ``transform_observation_spec``) and offline
on stored TensorDicts or replay-buffer samples (``forward``). Their keys come
from :mod:`actaim2.keys`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from .. import keys
from .geometry import VIEW_CHANNELS, VIEW_FRAMES, OrthoViews, fuse_point_cloud


def _require(td: TensorDictBase, in_keys, owner: str):
    missing = [k for k in in_keys if td.get(k, None) is None]
    if missing:
        raise KeyError(f"{owner} needs the keys {missing}, missing from a tensordict with keys "
                       f"{sorted(map(str, td.keys(include_nested=True, leaves_only=True)))}")


def _flat(td: TensorDictBase, key):
    """Flatten the tensordict's batch dims of ``td[key]`` into one: returns (tensor, batch_shape)."""
    x = td.get(key)
    bs = td.batch_size
    return x.reshape(-1, *x.shape[len(bs):]), bs


class FusedPointCloud(Transform):
    """Fuse every camera's RGB-D into one world-frame RGB point cloud of fixed size.

    Back-projection goes through pixel centres; points are bounded to a
    workspace box, voxel-averaged and sampled to ``num_points``.

    Args:
        num_points: points per cloud (default 16384).
        bounds: ``[2, 3]`` workspace box (world, metres), or None.
        voxel_size: voxel edge in metres (default 5 mm), or None.
        seed: seed of the point sampling, restarted at every call, so the same
            observation always gives the same cloud (a resumed collection, or two
            collector workers, see what one process saw).
        in_keys: rgb, depth, intrinsics, cam2world.
        out_keys: points, colours, mask.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from actaim2.envs import ManiSkillEnv
        >>> env = TransformedEnv(ManiSkillEnv("ActAIM2-Articulated-v1", object="door:0"),
        ...                      FusedPointCloud(num_points=4096))  # doctest: +SKIP
        >>> env.reset()["points"].shape  # doctest: +SKIP
        torch.Size([1, 4096, 3])
    """

    def __init__(self, *, num_points: int = 16384, bounds: torch.Tensor | None = None,
                 voxel_size: float | None = 0.005, seed: int = 0, in_keys=None, out_keys=None):
        in_keys = in_keys or [keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.CAM2WORLD]
        out_keys = out_keys or [keys.POINTS, keys.POINT_COLORS, keys.POINT_MASK]
        if len(in_keys) != 4 or len(out_keys) != 3:
            raise ValueError("FusedPointCloud takes in_keys (rgb, depth, intrinsics, cam2world) "
                             "and out_keys (points, colors, mask)")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.num_points = int(num_points)
        self.register_buffer("bounds", None if bounds is None else torch.as_tensor(bounds, dtype=torch.float32))
        self.voxel_size = voxel_size
        self.seed = seed

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        _require(next_tensordict, self.in_keys, type(self).__name__)
        (rgb, bs), (depth, _), (intr, _), (c2w, _) = (_flat(next_tensordict, k) for k in self.in_keys)
        pts, col, mask = fuse_point_cloud(rgb, depth, intr, c2w, num_points=self.num_points, bounds=self.bounds,
                                          voxel_size=self.voxel_size,
                                          generator=torch.Generator(device=rgb.device).manual_seed(self.seed))
        for key, val in zip(self.out_keys, (pts, col, mask), strict=True):
            next_tensordict.set(key, val.reshape(*bs, *val.shape[1:]))
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec.shape
        dev = observation_spec.device
        n = self.num_points
        observation_spec[self.out_keys[0]] = Unbounded(shape=(*shape, n, 3), dtype=torch.float32, device=dev)
        observation_spec[self.out_keys[1]] = Bounded(0.0, 1.0, shape=(*shape, n, 3), dtype=torch.float32, device=dev)
        observation_spec[self.out_keys[2]] = Categorical(2, shape=(*shape, n), dtype=torch.bool, device=dev)
        return observation_spec


class OrthographicViews(Transform):
    """Render a point cloud into RVT-style orthographic virtual views.

    Each view is ``S x S`` with channels :data:`~actaim2.envs.geometry.VIEW_CHANNELS`
    (RGB, depth, the point's workspace coordinates, RVT's pixel-location channels, occupancy).

    Args:
        views: an :class:`~actaim2.envs.geometry.OrthoViews` (workspace cube,
            image size, view names), or None to build one from ``bounds``.
        bounds: ``[2, 3]`` workspace box used when ``views`` is None.
        image_size: ``S`` when ``views`` is None (default 64).
        view_names: default top, front, back, left, right.
        in_keys: points, colours, mask; out_keys: the views ``[B, V, 10, S, S]``.
    """

    def __init__(self, views: OrthoViews | None = None, *, bounds: torch.Tensor | None = None,
                 image_size: int = 64, view_names: Sequence[str] = tuple(VIEW_FRAMES), in_keys=None,
                 out_keys=None):
        if views is None:
            if bounds is None:
                raise ValueError("OrthographicViews needs either views= or bounds= (the workspace box)")
            views = OrthoViews.from_bounds(torch.as_tensor(bounds), image_size=image_size, views=view_names)
        in_keys = in_keys or [keys.POINTS, keys.POINT_COLORS, keys.POINT_MASK]
        out_keys = out_keys or [keys.ORTHO_VIEWS]
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.views = views

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        _require(next_tensordict, self.in_keys, type(self).__name__)
        pts, bs = _flat(next_tensordict, self.in_keys[0])
        col, _ = _flat(next_tensordict, self.in_keys[1])
        mask, _ = _flat(next_tensordict, self.in_keys[2])
        out = self.views.render(pts, col, mask)
        next_tensordict.set(self.out_keys[0], out.reshape(*bs, *out.shape[1:]))
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        V, S = len(self.views.views), self.views.image_size
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, V, len(VIEW_CHANNELS), S, S), dtype=torch.float32,
            device=observation_spec.device)
        return observation_spec


class ObservationViews(TensorDictModuleBase):
    """Camera keys (under ``prefix``) -> RVT orthographic views of the fused point cloud.

    The cloud is fused from every camera, cropped to the views' workspace cube
    and splatted into the views of ``views`` (an
    :class:`~actaim2.envs.geometry.OrthoViews`, e.g. ``ActionPredictorConfig.ortho_views()``).

    Args:
        views: the orthographic views.
        prefix: where the camera keys are (``()`` for the root, ``"obs_init"``, ...).
        num_points: points of the fused cloud.
        seed: of the point sampling (reproducible views).
    """

    def __init__(self, views: OrthoViews, *, prefix=(), num_points: int = 8192, seed: int = 0):
        super().__init__()
        prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        self.in_keys = [(*prefix, k) if prefix else k for k in (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.CAM2WORLD)]
        self.out_keys = [keys.ORTHO_VIEWS]
        self.views = views
        self.num_points = num_points
        self.seed = seed
        c, h = views.center, views.half_size
        self.register_buffer("bounds", torch.stack([c - h, c + h]).float())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        _require(tensordict, self.in_keys, type(self).__name__)
        (rgb, bs), (depth, _), (intr, _), (c2w, _) = (_flat(tensordict, k) for k in self.in_keys)
        # a fresh generator per call: the same observation always gives the same cloud
        g = torch.Generator(device=rgb.device).manual_seed(self.seed)
        pts, col, mask = fuse_point_cloud(rgb, depth, intr, c2w, num_points=self.num_points,
                                          bounds=self.bounds.to(rgb.device), voxel_size=0.005, generator=g)
        v = self.views.render(pts, col, mask)
        tensordict.set(keys.ORTHO_VIEWS, v.reshape(*bs, *v.shape[1:]))
        return tensordict


class RandomViewShift(TensorDictModuleBase):
    """Training-time augmentation of key-pose samples: the scene and its key pose moved together.

    Each sample's orthographic views are shifted as if its point cloud had moved by a random whole
    number of voxels along each world axis, at most ``max_shift`` each way
    (:meth:`~actaim2.envs.geometry.OrthoViews.shift_views`), and its key pose's position by the same
    move; the rotation and the gripper are left as they are. A sample whose moved position would leave
    the workspace cube (less one voxel) is left unmoved (why: docs/experiments/view-augmentation.md).

    Args:
        views: the action predictor's :class:`~actaim2.envs.geometry.OrthoViews`.
        max_shift: voxels each way along each axis (0: samples pass unchanged).
        seed: of the module's own generator (the draws do not touch torch's global one). The
            generator's state is part of the module's ``state_dict``, so a training run resumed from
            a checkpoint (:func:`~actaim2.trainers.fit`) goes on with the draws it would have made.

    Keys: reads and writes :data:`~actaim2.keys.ORTHO_VIEWS` ``[B, V, 10, S, S]`` and
    :data:`~actaim2.keys.ACTION` ``[B, 8]`` (one batch dimension).
    """

    def __init__(self, views: OrthoViews, *, max_shift: int = 4, seed: int = 0):
        if int(max_shift) != max_shift or max_shift < 0:
            raise ValueError(f"RandomViewShift: max_shift must be a whole number of voxels >= 0, got {max_shift}")
        super().__init__()
        self.views = views
        self.max_shift = int(max_shift)
        self.generator = torch.Generator().manual_seed(seed)
        self.in_keys = [keys.ORTHO_VIEWS, keys.ACTION]
        self.out_keys = [keys.ORTHO_VIEWS, keys.ACTION]

    def get_extra_state(self) -> dict:
        return {"generator": self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        _require(tensordict, self.in_keys, type(self).__name__)
        if self.max_shift == 0:
            return tensordict
        views, action = tensordict.get(keys.ORTHO_VIEWS), tensordict.get(keys.ACTION)
        if views.dim() != 5 or action.dim() != 2:
            raise ValueError(f"{type(self).__name__} needs one batch dimension: views {tuple(views.shape)}, "
                             f"action {tuple(action.shape)}")
        B = views.shape[0]
        shift = torch.randint(-self.max_shift, self.max_shift + 1, (B, 3), generator=self.generator).float()
        ov = self.views
        moved = action[:, :3] + shift.to(action) * ov.pixel_size
        keep = ((moved - ov.center.to(action)).abs() <= ov.half_size - ov.pixel_size).all(-1, keepdim=True)
        shift = shift * keep.to(shift)
        action = torch.cat([torch.where(keep, moved, action[:, :3]), action[:, 3:]], -1)
        tensordict.set(keys.ORTHO_VIEWS, ov.shift_views(views, shift.to(views.device)))
        tensordict.set(keys.ACTION, action)
        return tensordict

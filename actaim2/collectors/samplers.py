"""Samplers of ActAIM2's data collection, as torchrl policies (TensorDictModules writing key poses).

None reads ground truth: each sees only the observation (the fused point cloud).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys
from ..envs.keypose import CLOSED, NUM_STAGES, OPEN, quat_to_matrix
from .policies import random_unit_quaternions


def clearance(points: torch.Tensor, cloud: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Distance from each of ``points`` ``[B, P, 3]`` to the nearest observed point of ``cloud`` ``[B, N, 3]``."""
    d = torch.cdist(points, cloud)
    if mask is not None:
        d = d.masked_fill(~mask[:, None, :], float("inf"))
    return d.min(-1).values


class RandomSampler(TensorDictModuleBase):
    """ActAIM2's random sampling on the observed point cloud.

    The interaction point p1 is a random point of the cloud, R0 a uniformly
    random rotation, p0 sits ``approach_distance`` behind p1 along R0's approach
    axis, and p2 is p1 moved by a random displacement inside the workspace box.
    A configuration whose p0 or p2 lies inside the observed geometry (closer
    than ``min_clearance`` to a cloud point) is rejected and drawn again.
    Sequence: ``{(p0,R0,open), (p1,R0,open), (p1,R0,closed), (p2,R0,closed)}``.

    Args:
        bounds: ``[2, 3]`` valid area for p1 and p2 (world, metres).
        approach_distance: |p0 - p1|.
        move_distance: ``(min, max)`` of |p2 - p1|.
        min_clearance: how far p0 and p2 must stay from the observed geometry.
        max_tries: draws per sample before keeping the best one.
        seed: the sampler's own generator.

    Keys: reads ``points`` and ``point_mask``; writes ``action`` ``[B, 4, 8]``.
    """

    def __init__(self, bounds: torch.Tensor, *, approach_distance: float = 0.1,
                 move_distance: tuple[float, float] = (0.05, 0.25), min_clearance: float = 0.02,
                 max_tries: int = 16, seed: int | None = None):
        super().__init__()
        self.in_keys = [keys.POINTS, keys.POINT_MASK]
        self.out_keys = [keys.ACTION]
        keys.assert_no_validation_keys(self.in_keys, owner="RandomSampler")
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.approach_distance = approach_distance
        self.move_distance = move_distance
        self.min_clearance = min_clearance
        self.max_tries = max_tries
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def _draw(self, cloud: torch.Tensor, mask: torch.Tensor, T: int):
        B, N, _ = cloud.shape
        g = self.generator
        w = mask.float() + 1e-12
        idx = torch.multinomial(w.cpu(), T, replacement=True, generator=g).to(cloud.device)  # [B, T]
        p1 = cloud.gather(1, idx[..., None].expand(-1, -1, 3))
        q = random_unit_quaternions(B * T, generator=g).to(cloud.device).reshape(B, T, 4)
        approach = quat_to_matrix(q)[..., :, 2]
        p0 = p1 - self.approach_distance * approach
        d = torch.randn((B, T, 3), generator=g).to(cloud.device)
        d = d / d.norm(dim=-1, keepdim=True)
        lo_m, hi_m = self.move_distance
        length = lo_m + (hi_m - lo_m) * torch.rand((B, T, 1), generator=g).to(cloud.device)
        lo, hi = self.bounds[0].to(cloud), self.bounds[1].to(cloud)
        p2 = (p1 + d * length).clamp(lo, hi)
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
        score = torch.where(inside_box, clear, clear - 1.0)
        ok = (clear >= self.min_clearance) & inside_box
        # the first draw that passes, else the one with the most clearance
        pick = torch.where(ok.any(1), ok.float().argmax(1), score.argmax(1))
        sel = lambda x: x.gather(1, pick[:, None, None].expand(-1, 1, x.shape[-1])).squeeze(1)  # noqa: E731
        p0, p1, p2, q = sel(p0), sel(p1), sel(p2), sel(q)
        pos = torch.stack([p0, p1, p1, p2], 1)
        grip = torch.tensor([OPEN, OPEN, CLOSED, CLOSED], device=cloud.device).expand(pos.shape[0], NUM_STAGES)
        act = torch.cat([pos, q[:, None].expand(-1, NUM_STAGES, 4), grip[..., None]], -1)
        tensordict.set(keys.ACTION, act.reshape(*lead, NUM_STAGES, 8))
        return tensordict

"""Simple key-pose policies: TensorDictModules that write ``"action"`` ``[B, 4, 8]``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys
from ..envs.keypose import CLOSED, NUM_STAGES, OPEN, quat_to_matrix, random_unit_quaternions


def approach_and_move(p1: torch.Tensor, q: torch.Tensor, *, approach_distance: float,
                      move_distance: tuple[float, float], bounds: torch.Tensor,
                      generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """p0 and p2 of ActAIM2's sequence for interaction points ``p1 [..., 3]`` and rotations ``q [..., 4]``.

    p0 sits ``approach_distance`` behind p1 along the gripper's approach axis (not
    clipped); p2 is p1 moved in a uniformly random direction by a length drawn
    from ``move_distance``, clipped to ``bounds``.
    """
    p0 = p1 - approach_distance * quat_to_matrix(q)[..., :, 2]
    d = torch.randn(p1.shape, generator=generator).to(p1.device)
    d = d / d.norm(dim=-1, keepdim=True)
    lo_m, hi_m = move_distance
    length = lo_m + (hi_m - lo_m) * torch.rand((*p1.shape[:-1], 1), generator=generator).to(p1.device)
    lo, hi = bounds[0].to(p1), bounds[1].to(p1)
    return p0, (p1 + d * length).clamp(lo, hi)


def grasp_sequence(p0: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``{(p0,R,open), (p1,R,open), (p1,R,closed), (p2,R,closed)}`` as flat key poses ``[n, 4, 8]``."""
    pos = torch.stack([p0, p1, p1, p2], 1)
    grip = torch.tensor([OPEN, OPEN, CLOSED, CLOSED], device=p1.device).expand(pos.shape[0], NUM_STAGES)
    return torch.cat([pos, q[:, None].expand(-1, NUM_STAGES, 4), grip[..., None]], -1)


class UniformKeyPosePolicy(TensorDictModuleBase):
    """Key poses with the interaction point uniform in a box and a rotation uniform in SO(3).

    The sequence is ActAIM2's ``{(p0,R,open), (p1,R,open), (p1,R,closed), (p2,R,closed)}``
    with ``p0 = p1 - approach_distance * z_R`` (behind the point along the gripper's
    approach axis) and ``p2 = p1 +`` a random displacement of ``move_distance``.
    It reads nothing but the batch size of the input (``out_keys = ["action"]``).

    Args:
        bounds: ``[2, 3]`` box for p1 (world, metres).
        approach_distance: distance of p0 behind p1.
        move_distance: ``(min, max)`` length of the p1 -> p2 move.
        seed: seed of the policy's own generator.
    """

    def __init__(self, bounds: torch.Tensor, *, approach_distance: float = 0.1,
                 move_distance: tuple[float, float] = (0.08, 0.2), seed: int | None = None):
        super().__init__()
        self.in_keys = []
        self.out_keys = [keys.ACTION]
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.approach_distance = approach_distance
        self.move_distance = move_distance
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def sample(self, n: int) -> torch.Tensor:
        g = self.generator
        lo, hi = self.bounds[0].cpu(), self.bounds[1].cpu()
        p1 = lo + (hi - lo) * torch.rand((n, 3), generator=g)
        q = random_unit_quaternions(n, generator=g)
        p0, p2 = approach_and_move(p1, q, approach_distance=self.approach_distance, move_distance=self.move_distance,
                                   bounds=self.bounds.cpu(), generator=g)
        return grasp_sequence(p0.clamp(lo, hi), p1, p2, q)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        n = int(torch.Size(shape).numel())
        act = self.sample(n).reshape(*shape, NUM_STAGES, 8).to(tensordict.device or "cpu")
        tensordict.set(keys.ACTION, act)
        return tensordict


def use_file_system_sharing() -> None:
    """Share tensors between collector processes through files rather than file descriptors.

    torchrl's multi-process collectors pass tensors to workers at start-up; in
    containers where file-descriptor passing is restricted, a spawned worker
    fails with "unable to resize file". The ``file_system`` strategy avoids it.
    """
    import torch.multiprocessing as mp

    mp.set_sharing_strategy("file_system")

"""A native torchrl environment for ManiSkill3.

torchrl ships no ManiSkill wrapper, and its ``GymWrapper`` fails on ManiSkill
because observations are batched ``(num_envs, ...)`` even for one env while the
action space is not. :class:`ManiSkillEnv` wraps any ManiSkill3 env id (ours and
the built-in ones), keeps torch tensors on the simulator's device, and lays the
observation out in the key schema of :mod:`actaim2.keys`:

- ``obs_mode="state"`` envs give a flat ``"observation"``;
- dict observations give ``("agent", k)`` and ``("extra", k)`` entries;
- cameras are stacked along a view dimension: ``rgb`` ``[B, V, H, W, 3]`` uint8,
  ``depth`` ``[B, V, H, W, 1]`` float metres (ManiSkill's int16 millimetres
  converted), optional ``segmentation``, ``intrinsics`` ``[B, V, 3, 3]``,
  ``extrinsics`` (world -> camera, OpenCV) ``[B, V, 3, 4]`` and ``cam2world``
  ``[B, V, 4, 4]``.

Simulator ``info`` entries (``success``, ...) and the task's ground truth are
privileged: they go under the ``"validation"`` prefix, which no policy reads.
"""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .. import keys


def _as_tensor(x, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device)
    return torch.as_tensor(np.asarray(x), device=device)


def stack_cameras(sensor_data: Mapping, sensor_param: Mapping) -> dict[str, torch.Tensor]:
    """Stack ManiSkill's per-camera ``sensor_data`` / ``sensor_param`` into the view-stacked schema.

    Args:
        sensor_data: ``{camera: {"rgb": [B,H,W,3] uint8, "depth": [B,H,W,1] int16 mm, ...}}``.
        sensor_param: ``{camera: {"intrinsic_cv": [B,3,3], "extrinsic_cv": [B,3,4], ...}}``.

    Returns:
        A dict keyed by :mod:`actaim2.keys` names with a view dimension after the batch.

    Raises:
        ValueError: cameras of different sizes, or a camera missing its parameters.
    """
    names = list(sensor_data)  # the cameras in the dict's order
    if not names:
        return {}
    sizes = {n: tuple(sensor_data[n]["rgb"].shape[-3:-1]) if "rgb" in sensor_data[n]
             else tuple(next(iter(sensor_data[n].values())).shape[-3:-1]) for n in names}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"cameras must share one image size to be stacked, got {sizes}; "
                         "give every camera the same width and height")
    out: dict[str, torch.Tensor] = {}
    first = sensor_data[names[0]]
    if "rgb" in first:
        out[keys.RGB] = torch.stack([sensor_data[n]["rgb"] for n in names], 1).clone()
    if "depth" in first:
        depth = torch.stack([sensor_data[n]["depth"] for n in names], 1)
        out[keys.DEPTH] = depth.to(torch.float32) / 1000.0 if not depth.is_floating_point() else depth.clone()
    if "segmentation" in first:
        out[keys.SEGMENTATION] = torch.stack([sensor_data[n]["segmentation"] for n in names], 1).to(torch.int32)
    for n in names:
        if n not in sensor_param or "intrinsic_cv" not in sensor_param[n]:
            raise ValueError(f"camera {n!r} has no intrinsic_cv / extrinsic_cv parameters")
    intr = torch.stack([sensor_param[n]["intrinsic_cv"] for n in names], 1).to(torch.float32)
    extr = torch.stack([sensor_param[n]["extrinsic_cv"] for n in names], 1).to(torch.float32)
    world2cam = torch.zeros((*extr.shape[:-2], 4, 4), dtype=torch.float32, device=extr.device)
    world2cam[..., :3, :] = extr
    world2cam[..., 3, 3] = 1.0
    out[keys.INTRINSICS] = intr
    out[keys.EXTRINSICS] = extr
    out[keys.CAM2WORLD] = torch.linalg.inv(world2cam.double()).float().contiguous()  # (inv returns column-major)
    return out


def _spec_for(value: torch.Tensor):
    if value.dtype == torch.bool:
        return Categorical(2, shape=value.shape, dtype=torch.bool, device=value.device)
    if value.dtype == torch.uint8:
        return Bounded(0, 255, shape=value.shape, dtype=torch.uint8, device=value.device)
    return Unbounded(shape=value.shape, dtype=value.dtype, device=value.device)


def spec_from_tensordict(td: TensorDictBase, *, exclude=()) -> Composite:
    """A ``Composite`` spec that describes ``td`` (nested tensordicts keep their own batch size)."""
    spec = Composite(shape=td.batch_size, device=td.device)
    for key, value in td.items():
        if key in exclude:
            continue
        spec[key] = spec_from_tensordict(value) if isinstance(value, TensorDictBase) else _spec_for(value)
    return spec


class ManiSkillEnv(EnvBase):
    """torchrl env over a ManiSkill3 env, CPU or GPU simulation, one or many parallel envs.

    Args:
        env: a ManiSkill env id (``"PickCube-v1"``, ``"ActAIM2-Articulated-v1"``) or
            an already made ManiSkill env.
        num_envs: parallel envs (more than 1 needs the GPU simulation).
        obs_mode, control_mode, render_backend, sim_backend: passed to ``gym.make``.
        include_validation: write the task's ground truth and the simulator's info
            under ``"validation"`` (default True; these keys are never read by policies).
        **kwargs: further ``gym.make`` keyword arguments (e.g. ``object=``, ``camera_width=``).

    The batch size is always ``[num_envs]``.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = ManiSkillEnv("PickCube-v1", obs_mode="state")  # doctest: +SKIP
        >>> check_env_specs(env)  # doctest: +SKIP
        >>> td = env.rollout(3)  # doctest: +SKIP
    """

    def __init__(self, env: str | gym.Env, *, num_envs: int = 1, obs_mode: str = "rgbd",
                 control_mode: str | None = None, render_backend: str | None = None,
                 sim_backend: str = "auto", include_validation: bool = True, **kwargs):
        if isinstance(env, str):
            make_kwargs = dict(num_envs=num_envs, obs_mode=obs_mode, sim_backend=sim_backend, **kwargs)
            if control_mode is not None:
                make_kwargs["control_mode"] = control_mode
            if render_backend is not None:
                make_kwargs["render_backend"] = render_backend
            try:
                import mani_skill.envs  # noqa: F401  (registers the built-in tasks)

                from . import task  # noqa: F401  (registers ours)
            except ImportError as e:  # pragma: no cover
                raise ImportError("ManiSkillEnv needs mani-skill installed") from e
            self._env = gym.make(env, **make_kwargs)
            self.env_id = env
        else:
            self._env = env
            self.env_id = getattr(getattr(env, "spec", None), "id", type(env.unwrapped).__name__)
        base = self._env.unwrapped
        self.num_envs = int(base.num_envs)
        self.include_validation = include_validation
        super().__init__(device=base.device, batch_size=torch.Size([self.num_envs]))
        self._seed: int | None = None
        obs, info = self._env.reset()
        self._make_specs(self._to_td(obs, info))

    # --- properties ---------------------------------------------------------------------
    @property
    def base_env(self):
        """The unwrapped ManiSkill env."""
        return self._env.unwrapped

    @property
    def camera_names(self) -> list[str]:
        return list(getattr(self.base_env, "_sensors", {}).keys())

    # --- conversion ---------------------------------------------------------------------
    def _validation(self, info: Mapping | None) -> dict[str, torch.Tensor]:
        out = {}
        gt = getattr(self.base_env, "ground_truth", None)
        if callable(gt):
            out.update(gt())
        for k, v in (info or {}).items():
            if k == "elapsed_steps" or isinstance(v, Mapping):
                continue
            t = _as_tensor(v, self.device)
            if t.shape[:1] == (self.num_envs,):
                out[k] = t
        return out

    def _to_td(self, obs, info: Mapping | None) -> TensorDict:
        td = TensorDict({}, batch_size=self.batch_size, device=self.device)
        if isinstance(obs, torch.Tensor):
            td.set(keys.STATE, obs.to(self.device))
        else:
            for group in ("agent", "extra"):
                for k, v in (obs.get(group) or {}).items():
                    if isinstance(v, Mapping):
                        for kk, vv in v.items():
                            td.set((group, k, kk), _as_tensor(vv, self.device))
                    else:
                        td.set((group, k), _as_tensor(v, self.device))
            if obs.get("sensor_data"):
                for k, v in stack_cameras(obs["sensor_data"], obs["sensor_param"]).items():
                    td.set(k, v)
            for k, v in obs.items():
                if k not in ("agent", "extra", "sensor_data", "sensor_param") and isinstance(v, torch.Tensor):
                    td.set(k, v.to(self.device))
        if self.include_validation:
            for k, v in self._validation(info).items():
                td.set((keys.VALIDATION, k), v)
        return td

    def _make_specs(self, td: TensorDict) -> None:
        self.observation_spec = spec_from_tensordict(td)
        space = getattr(self.base_env, "single_action_space", self._env.action_space)
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"{self.env_id}: only Box action spaces are supported, got {space}")
        low = torch.as_tensor(space.low, dtype=torch.float32, device=self.device).expand(*self.batch_size, *space.shape)
        high = torch.as_tensor(space.high, dtype=torch.float32, device=self.device).expand(*self.batch_size, *space.shape)
        self.action_spec = Bounded(low.clone(), high.clone(), shape=(*self.batch_size, *space.shape),
                                   dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(*self.batch_size, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(*self.batch_size, 1), dtype=torch.bool, device=self.device)
             for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)},
            shape=self.batch_size, device=self.device)

    @staticmethod
    def _flag(x, n, device) -> torch.Tensor:
        t = _as_tensor(x, device).to(torch.bool).reshape(-1)
        if t.numel() == 1 and n > 1:
            t = t.expand(n)
        return t.reshape(n, 1)

    # --- EnvBase API --------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        options = {}
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and not bool(mask.all()):
            options["env_idx"] = mask.reshape(-1).nonzero().squeeze(-1).to(self.device)
        seed, self._seed = self._seed, None
        obs, info = self._env.reset(seed=seed, options=options)
        td = self._to_td(obs, info)
        for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED):
            td.set(k, torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        obs, reward, terminated, truncated, info = self._env.step(action)
        td = self._to_td(obs, info)
        n = self.num_envs
        td.set(keys.REWARD, _as_tensor(reward, self.device).to(torch.float32).reshape(n, 1))
        term = self._flag(terminated, n, self.device)
        trunc = self._flag(truncated, n, self.device)
        td.set(keys.TERMINATED, term)
        td.set(keys.TRUNCATED, trunc)
        td.set(keys.DONE, term | trunc)
        return td

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed

    # --- extras -------------------------------------------------------------------------
    def capture(self, *, hide_robot: bool = False) -> TensorDict:
        """Render every camera now and return the view-stacked camera keys.

        ``hide_robot=True`` needs a task with ``capture_sensors`` (ours); it gives
        the robot-hidden O_init / O_final observations.
        """
        base = self.base_env
        if hasattr(base, "capture_sensors"):
            raw = base.capture_sensors(hide_robot=hide_robot)
        elif hide_robot:
            raise NotImplementedError(f"{self.env_id} cannot hide its robot; use ActAIM2-Articulated-v1")
        else:
            raw = dict(sensor_data=base._get_obs_sensor_data(), sensor_param=base.get_sensor_params())
        return TensorDict(stack_cameras(raw["sensor_data"], raw["sensor_param"]),
                          batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True):
        try:
            self._env.close()
        finally:
            super().close(raise_if_closed=raise_if_closed)

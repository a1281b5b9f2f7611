"""torchrl envs over the key-pose primitive.

:class:`KeyPoseEnv` has two modes:

- **trajectory** (default): one ``step`` executes a whole four-key-pose
  trajectory. The action is ``[B, 4, 8]`` (see :mod:`actaim2.envs.keypose`),
  every episode is one step long, so any torchrl collector (``Collector``,
  ``MultiSyncCollector`` over worker processes) gathers one trajectory per
  frame from any policy that writes key poses.
- **stepwise**: one ``step`` executes one key pose (action ``[B, 8]``) and
  returns O_i, for closed-loop evaluation; an episode is four steps.

Observation layout (both modes), batch ``[B]``:

- camera keys (``rgb``, ``depth``, ``intrinsics``, ``extrinsics``, ``cam2world``):
  the scene with the robot visible (at reset: the home pose; after a step: at
  the last key pose reached);
- ``obs_init``: camera keys with the robot hidden, captured at reset (O_init);
- ``agent`` ``qpos`` / ``qvel`` and ``extra`` ``tcp_pose`` (proprioception);
- ``stage`` ``[B]``: the number of key poses executed in this episode;
- trajectory mode only, written by a step and zero at reset:
  ``obs_keyposes`` (camera keys ``[B, 4, V, ...]``, O_0..O_3), ``obs_final``
  (robot hidden) and ``primitive`` (``valid``, ``within_reach``, ``reached``,
  ``ik_ok``, ``pos_error``, ``rot_error``, ``steps``, ``grasped``);
- ``validation`` (never read by policies): the object's joint values and limits,
  and after a step ``object_qpos_before`` / ``object_delta``.

Invalid key poses are never executed silently: the robot holds still and
``("primitive", "valid")`` is False.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .. import keys
from .keypose import KEYPOSE_DIM, NUM_STAGES, OPEN, KeyPoses
from .maniskill_env import spec_from_tensordict
from .primitive import KeyPosePrimitive, PrimitiveConfig
from .task import ENV_ID


class KeyPoseEnv(EnvBase):
    """A torchrl env whose step executes key poses on ``ActAIM2-Articulated-v1``.

    Args:
        object: object spec for the task (``"category:index"``, a folder, an asset).
        stepwise: one key pose per step (closed-loop evaluation) instead of one trajectory.
        num_envs: parallel envs (more than one needs the GPU simulation).
        camera_width, camera_height, num_cameras: the task's cameras.
        sim_backend: ``"auto"``, ``"physx_cpu"`` or ``"physx_cuda"``.
        primitive_config: a :class:`~actaim2.envs.primitive.PrimitiveConfig`.
        include_validation: write the validation-only ground truth (default True).
        **task_kwargs: further keyword arguments of the task.

    Examples:
        >>> env = KeyPoseEnv("storage_furniture:0", camera_width=64, camera_height=64)  # doctest: +SKIP
        >>> td = env.rand_step(env.reset())  # doctest: +SKIP
        >>> td["next", "primitive", "reached"].shape  # doctest: +SKIP
        torch.Size([1, 4])
    """

    def __init__(self, object="storage_furniture:0", *, stepwise: bool = False, num_envs: int = 1,
                 camera_width: int = 128, camera_height: int = 128, num_cameras: int = 5,
                 sim_backend: str = "auto", primitive_config: PrimitiveConfig | None = None,
                 include_validation: bool = True, **task_kwargs):
        gpu = sim_backend in ("physx_cuda", "gpu") or (sim_backend == "auto" and num_envs > 1)
        control_mode = "pd_ee_pose" if gpu else "pd_joint_pos"
        obs_mode = "state"  # physics steps render nothing; cameras are captured at key poses only
        # render on the CPU when there is no CUDA, rather than ask for CUDA and fall back with a warning
        task_kwargs.setdefault("render_backend", "gpu" if torch.cuda.is_available() else "cpu")
        self._gym = gym.make(ENV_ID, object=object, num_envs=num_envs, obs_mode=obs_mode,
                             control_mode=control_mode, sim_backend=sim_backend, camera_width=camera_width,
                             camera_height=camera_height, num_cameras=num_cameras, reconfiguration_freq=0,
                             **task_kwargs)
        base = self._gym.unwrapped
        super().__init__(device=base.device, batch_size=torch.Size([base.num_envs]))
        self.stepwise = bool(stepwise)
        self.include_validation = include_validation
        self.primitive = KeyPosePrimitive(self._gym, primitive_config)
        self._seed: int | None = None
        self._stage = torch.zeros(self.batch_size, dtype=torch.long, device=self.device)
        self._grip_prev = torch.full(self.batch_size, OPEN, device=self.device)
        self._obs_init: TensorDict | None = None
        self._gt_start: dict | None = None
        sample = self._reset()
        self._make_specs(sample)

    # --- properties ---------------------------------------------------------------------
    @property
    def base_env(self):
        """The unwrapped ManiSkill task."""
        return self._gym.unwrapped

    @property
    def workspace(self) -> torch.Tensor:
        """``[2, 3]`` box that key poses must lie in."""
        return self.primitive.workspace

    # --- helpers ------------------------------------------------------------------------
    def _proprio(self, td: TensorDictBase) -> None:
        agent = self.base_env.agent
        td.set(keys.AGENT_QPOS, agent.robot.get_qpos().to(self.device))
        td.set(keys.AGENT_QVEL, agent.robot.get_qvel().to(self.device))
        td.set(keys.TCP_POSE, agent.tcp.pose.raw_pose.to(self.device))

    def _validation(self, td: TensorDictBase, record: dict | None = None) -> None:
        if not self.include_validation:
            return
        gt = self.primitive.ground_truth()
        td.set(keys.GT_QPOS, gt["object_qpos"])
        td.set(keys.GT_QLIMITS, gt["object_qlimits"])
        td.set(keys.GT_DOF_MASK, gt["object_dof_mask"])
        before = record.get(keys.GT_QPOS_BEFORE) if record else None
        td.set(keys.GT_QPOS_BEFORE, before if before is not None else gt["object_qpos"])
        delta = record.get(keys.GT_DELTA) if record else None
        td.set(keys.GT_DELTA, delta if delta is not None else torch.zeros_like(gt["object_qpos"]))

    def _placeholders(self, td: TensorDictBase, cams: TensorDict) -> None:
        """Zero trajectory records (reset outputs them so the spec holds one layout)."""
        if self.stepwise:
            td.set(keys.OBS_FINAL, torch.zeros_like(cams))
            td.set((keys.PRIMITIVE, "reached"), torch.zeros(self.batch_size, dtype=torch.bool, device=self.device))
            td.set((keys.PRIMITIVE, "valid"), torch.zeros(self.batch_size, dtype=torch.bool, device=self.device))
            return
        B = self.batch_size[0]
        td.set(keys.OBS_KEYPOSES, torch.zeros_like(cams).unsqueeze(1).expand(B, NUM_STAGES).clone())
        td.set(keys.OBS_FINAL, torch.zeros_like(cams))
        z4 = torch.zeros((B, NUM_STAGES), device=self.device)
        prim = {"valid": torch.zeros(B, dtype=torch.bool), "within_reach": torch.zeros(B, dtype=torch.bool),
                "grasped": torch.zeros(B, dtype=torch.bool), "reached": z4.bool(), "ik_ok": z4.bool(),
                "pos_error": z4, "rot_error": z4, "steps": z4.long()}
        for k, v in prim.items():
            td.set((keys.PRIMITIVE, k), v.to(self.device))

    def _make_specs(self, td: TensorDict) -> None:
        self.observation_spec = spec_from_tensordict(td, exclude=(keys.DONE, keys.TERMINATED, keys.TRUNCATED))
        ws = self.workspace.to(self.device)
        lo = torch.cat([ws[0], -torch.ones(4, device=self.device), torch.zeros(1, device=self.device)])
        hi = torch.cat([ws[1], torch.ones(4, device=self.device), torch.ones(1, device=self.device)])
        shape = (*self.batch_size, KEYPOSE_DIM) if self.stepwise else (*self.batch_size, NUM_STAGES, KEYPOSE_DIM)
        self.action_spec = Bounded(lo.expand(shape).clone(), hi.expand(shape).clone(), shape=shape,
                                   dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(*self.batch_size, 1), device=self.device)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(*self.batch_size, 1), dtype=torch.bool, device=self.device)
             for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)},
            shape=self.batch_size, device=self.device)

    # --- EnvBase API --------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed, self._seed = self._seed, None
        mask = None if tensordict is None else tensordict.get("_reset", None)
        options = {}
        if mask is not None and not bool(mask.all()):
            options["env_idx"] = mask.reshape(-1).nonzero().squeeze(-1).to(self.device)
        self._gym.reset(seed=seed, options=options)
        cams = self.primitive.capture(hide_robot=False)
        obs_init = self.primitive.capture(hide_robot=True)
        self._obs_init = obs_init
        self._stage.zero_()
        self._grip_prev.fill_(OPEN)
        self._gt_start = self.primitive.ground_truth()
        td = cams.clone(False)
        td.set(keys.OBS_INIT, obs_init)
        td.set(keys.STAGE, self._stage.clone())
        self._proprio(td)
        self._placeholders(td, cams)
        self._validation(td)
        for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED):
            td.set(k, torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if self.stepwise:
            return self._step_one(action)
        kp = KeyPoses.from_action(action.to(self.device))
        rec = self.primitive.execute(kp, on_invalid="flag", capture=True, obs_init=self._obs_init)
        td = rec.get(keys.OBS_KEYPOSES)[:, -1].clone(False)  # the scene at the last key pose
        td.set(keys.OBS_INIT, rec.get(keys.OBS_INIT))
        td.set(keys.OBS_KEYPOSES, rec.get(keys.OBS_KEYPOSES))
        td.set(keys.OBS_FINAL, rec.get(keys.OBS_FINAL))
        td.set(keys.PRIMITIVE, rec.get(keys.PRIMITIVE))
        self._stage.fill_(NUM_STAGES)
        td.set(keys.STAGE, self._stage.clone())
        self._proprio(td)
        self._validation(td, {k: rec.get(k) for k in (keys.GT_QPOS_BEFORE, keys.GT_DELTA) if k in rec.keys(True)})
        return self._finish(td, done=torch.ones(self.batch_size, dtype=torch.bool, device=self.device))

    def _step_one(self, action: torch.Tensor) -> TensorDictBase:
        kp = KeyPoses.from_action(action.to(self.device)[:, None])
        kp, valid, _ = self.primitive.sanitize(kp, on_invalid="flag")
        active = valid & (self._stage < NUM_STAGES)
        res = self.primitive.run_stage(kp.position[:, 0], kp.quaternion[:, 0], kp.gripper[:, 0], self._grip_prev,
                                       active)
        self._grip_prev = torch.where(active, kp.gripper[:, 0], self._grip_prev)
        self._stage = self._stage + active.long()
        td = self.primitive.capture(hide_robot=False)
        done = self._stage >= NUM_STAGES
        td.set(keys.OBS_INIT, self._obs_init)
        td.set(keys.OBS_FINAL, self.primitive.capture(hide_robot=True) if bool(done.any()) else torch.zeros_like(self._obs_init))
        td.set((keys.PRIMITIVE, "reached"), res["reached"])
        td.set((keys.PRIMITIVE, "valid"), valid)
        td.set(keys.STAGE, self._stage.clone())
        self._proprio(td)
        record = self.primitive.validation_record(self._gt_start) if self.include_validation else None
        self._validation(td, record)
        return self._finish(td, done=done)

    def _finish(self, td: TensorDictBase, *, done: torch.Tensor) -> TensorDictBase:
        td.set(keys.REWARD, torch.zeros((*self.batch_size, 1), device=self.device))
        d = done.reshape(*self.batch_size, 1)
        td.set(keys.DONE, d)
        td.set(keys.TERMINATED, d.clone())
        td.set(keys.TRUNCATED, torch.zeros_like(d))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed

    def close(self, *, raise_if_closed: bool = True):
        try:
            self._gym.close()
        finally:
            super().close(raise_if_closed=raise_if_closed)

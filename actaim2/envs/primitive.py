"""Execute four key poses in ManiSkill and record the whole trajectory.

:class:`KeyPosePrimitive` drives the Panda of an ``ActAIM2-Articulated-v1`` env
(``control_mode="pd_joint_pos"`` or ``"pd_ee_pose"``) through the key poses with end-effector
waypoints about every centimetre (one jump per key pose loses the grip),
opens or closes the gripper as each key pose asks, limits the time of each
stage, and records whether each pose was reached. It renders only where an
observation is needed: O_init (robot hidden) before the first stage, O_i at
each key pose, O_final (robot hidden) after the last; make the env with
``obs_mode="state"`` so that physics steps render nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sapien
import torch
from tensordict import TensorDict

from .. import keys
from ..robot import SHOULDER
from .keypose import (
    NUM_STAGES,
    OPEN,
    InvalidKeyPoseError,
    KeyPoses,
    matrix_to_quat,
    quat_angle,
    quat_to_euler_xyz,
    quat_to_matrix,
    slerp,
)
from .maniskill_env import stack_cameras
from .task import joint_change


@dataclass
class PrimitiveConfig:
    """Settings of :class:`KeyPosePrimitive`.

    Attributes:
        waypoint_spacing: metres between end-effector waypoints.
        rotation_spacing: radians between waypoints.
        steps_per_waypoint: control steps per waypoint.
        settle_steps: control steps holding a key pose before its error is measured.
        gripper_steps: control steps to open or close the gripper.
        max_steps_per_stage: time limit of one stage (control steps).
        pos_tolerance, rot_tolerance: a key pose counts as reached within these.
        reach_radius: positions farther than this from the shoulder are rejected.
    """

    waypoint_spacing: float = 0.01
    rotation_spacing: float = 0.06
    steps_per_waypoint: int = 1
    settle_steps: int = 6
    gripper_steps: int = 10
    max_steps_per_stage: int = 120
    pos_tolerance: float = 0.02
    rot_tolerance: float = 0.2
    reach_radius: float = 1.0


class KeyPosePrimitive:
    """Executes :class:`~actaim2.envs.keypose.KeyPoses` on an ``ActAIM2-Articulated-v1`` env.

    Args:
        env: the ManiSkill env (wrapped or not) made with ``control_mode="pd_joint_pos"``
            (waypoints through pinocchio IK, then joint PD control: the CPU default)
            or ``"pd_ee_pose"`` (ManiSkill's batched end-effector control, for the GPU sim).
        config: a :class:`PrimitiveConfig`.

    Key poses must lie in :attr:`workspace`, the object's box from ``workspace_bounds(margin=0.3)``
    (None, no check, for a task without one).

    Examples:
        >>> import gymnasium as gym
        >>> env = gym.make("ActAIM2-Articulated-v1", object="storage_furniture:0", obs_mode="state",
        ...                control_mode="pd_joint_pos", camera_width=64, camera_height=64)  # doctest: +SKIP
        >>> env.reset(seed=0)  # doctest: +SKIP
        >>> traj = KeyPosePrimitive(env).execute(keyposes)  # doctest: +SKIP
        >>> traj["primitive", "reached"]  # doctest: +SKIP
    """

    def __init__(self, env, config: PrimitiveConfig | None = None):
        self.base = env.unwrapped if hasattr(env, "unwrapped") else env
        mode = getattr(self.base, "control_mode", None)
        if mode not in ("pd_joint_pos", "pd_ee_pose"):
            raise ValueError(f"KeyPosePrimitive needs control_mode 'pd_joint_pos' (IK + joint control, the CPU "
                             f"default) or 'pd_ee_pose' (batched, for the GPU sim); the env has {mode!r}")
        self.joint_control = mode == "pd_joint_pos"
        self.config = config or PrimitiveConfig()
        self.device = self.base.device
        self.num_envs = self.base.num_envs
        self.workspace = self.base.workspace_bounds(margin=0.3) if hasattr(self.base, "workspace_bounds") else None
        self.control_steps = 0  # control steps taken since construction (for benchmarks)
        if self.joint_control:
            robot = self.base.agent.robot
            self._pin = robot.create_pinocchio_model()
            names = [link.name for link in robot.get_links()]
            self._ee_index = names.index(self.base.agent.tcp.name)
            self._qlimits = robot.get_qlimits()[0].cpu().numpy()
            n_arm = len(self.base.agent.arm_joint_names)
            self._n_arm = n_arm
            self._ik_mask = np.array([1] * n_arm + [0] * (self._qlimits.shape[0] - n_arm), dtype=np.int32)

    # --- helpers ------------------------------------------------------------------------
    def _tcp(self) -> tuple[torch.Tensor, torch.Tensor]:
        pose = self.base.agent.tcp.pose
        return pose.p.clone(), pose.q.clone()

    def _root(self) -> tuple[torch.Tensor, torch.Tensor]:
        pose = self.base.agent.robot.pose
        return pose.p, pose.q

    def _to_root(self, p: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World -> robot-root frame, for ``p [..., B, 3]`` and ``q [..., B, 4]``."""
        rp, rq = self._root()
        R = quat_to_matrix(rq).to(p)  # [B, 3, 3]
        p_root = torch.einsum("bji,...bj->...bi", R, p - rp.to(p))
        q_root = matrix_to_quat(R.transpose(-1, -2) @ quat_to_matrix(q))
        return p_root, q_root

    def _step(self, action: torch.Tensor) -> None:
        step = getattr(self.base, "_step_action", None)
        action = action.to(self.device, torch.float32)
        for _ in range(self.config.steps_per_waypoint):
            if step is not None:  # physics only: no observation, reward or info is computed
                step(action)
            else:  # pragma: no cover
                self.base.step(action)
            self.control_steps += 1

    @staticmethod
    def _grip_command(gripper: torch.Tensor) -> torch.Tensor:
        return torch.where(gripper > 0.5, torch.ones_like(gripper), -torch.ones_like(gripper))[..., None]

    def _ik_path(self, wp_p: torch.Tensor, wp_q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint targets along waypoints ``[n, B, 3/4]`` (root frame), warm-started from the current qpos.

        Returns ``(arm targets [n, B, n_arm], ik_ok [B])``; a waypoint without an
        IK solution inside the joint limits keeps the last good target.
        """
        n, B = wp_p.shape[:2]
        qpos = self.base.agent.robot.get_qpos().cpu().numpy().astype(np.float64)
        P, Q = wp_p.cpu().double().numpy(), wp_q.cpu().double().numpy()
        lo, hi = self._qlimits[:, 0] - 1e-4, self._qlimits[:, 1] + 1e-4
        out = np.zeros((n, B, self._n_arm))
        ok_all = np.ones(B, dtype=bool)
        for b in range(B):
            q = qpos[b]
            for k in range(n):
                res, ok, _ = self._pin.compute_inverse_kinematics(
                    self._ee_index, sapien.Pose(P[k, b], Q[k, b]), initial_qpos=q, active_qmask=self._ik_mask,
                    max_iterations=100)
                if ok and np.all(res[: self._n_arm] >= lo[: self._n_arm]) and np.all(res[: self._n_arm] <= hi[: self._n_arm]):
                    q = res
                else:
                    ok_all[b] = False
                out[k, b] = q[: self._n_arm]
        return torch.as_tensor(out, dtype=torch.float32), torch.as_tensor(ok_all)

    def _follow(self, wp_p: torch.Tensor, wp_q: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
        """Track world-frame waypoints ``[n, B, 3/4]`` with the gripper command held; returns ik_ok ``[B]``."""
        pr, qr = self._to_root(wp_p, wp_q)
        grip = self._grip_command(gripper).cpu()
        if self.joint_control:
            path, ok = self._ik_path(pr, qr)
            for k in range(path.shape[0]):
                self._step(torch.cat([path[k], grip], -1))
            return ok
        euler = quat_to_euler_xyz(qr).cpu()  # one float64 conversion for the whole stage
        for k in range(pr.shape[0]):
            self._step(torch.cat([pr[k].cpu(), euler[k], grip], -1))
        return torch.ones(self.num_envs, dtype=torch.bool)

    def reachable(self, kp: KeyPoses) -> torch.Tensor:
        """``[B]``: every position within ``reach_radius`` of the shoulder."""
        rp, _ = self._root()
        shoulder = rp + torch.tensor(SHOULDER, device=rp.device)
        d = (kp.position.to(rp.device) - shoulder[:, None]).norm(dim=-1)
        return (d <= self.config.reach_radius).all(-1)

    # --- execution ----------------------------------------------------------------------
    def _stage(self, target_p, target_q, grip_during, grip_after, active) -> dict[str, torch.Tensor]:
        cfg = self.config
        start_p, start_q = self._tcp()
        dist = (target_p - start_p).norm(dim=-1)
        ang = quat_angle(start_q, target_q)
        n = torch.maximum(torch.ceil(dist / cfg.waypoint_spacing), torch.ceil(ang / cfg.rotation_spacing)).clamp(min=1)
        budget = max(1, cfg.max_steps_per_stage - cfg.settle_steps - cfg.gripper_steps)
        n_max = int(min(n.max().item(), budget))
        # waypoints [n_max, B]; envs that are not active hold their current pose
        t = (torch.arange(1, n_max + 1, device=n.device)[:, None] / n[None]).clamp(max=1.0)[..., None]
        wp_p = torch.where(active[None, :, None], start_p + (target_p - start_p) * t, start_p)
        wp_q = torch.where(active[None, :, None], slerp(start_q.expand(n_max, -1, -1), target_q.expand(n_max, -1, -1), t),
                           start_q)
        ik_ok = self._follow(wp_p, wp_q, grip_during).to(self.device)
        steps = torch.full((self.num_envs,), n_max, dtype=torch.long)
        changed = (grip_after > 0.5) != (grip_during > 0.5)
        hold = cfg.settle_steps + (cfg.gripper_steps if bool(changed.any()) else 0)
        self._follow(wp_p[-1:].expand(hold, -1, -1), wp_q[-1:].expand(hold, -1, -1), grip_after)
        steps += hold
        tcp_p, tcp_q = self._tcp()
        pos_err = (tcp_p - target_p).norm(dim=-1)
        rot_err = quat_angle(tcp_q, target_q)
        reached = active & ik_ok & (pos_err <= cfg.pos_tolerance) & (rot_err <= cfg.rot_tolerance) & \
            (n <= budget).to(active.device)
        return dict(reached=reached, ik_ok=ik_ok, pos_error=pos_err, rot_error=rot_err, steps=steps)

    def capture(self, *, hide_robot: bool) -> TensorDict:
        """All cameras now, in the view-stacked key schema, ``[num_envs]``."""
        raw = self.base.capture_sensors(hide_robot=hide_robot)
        return TensorDict(stack_cameras(raw["sensor_data"], raw["sensor_param"]), batch_size=[self.num_envs],
                          device=self.device)

    def ground_truth(self) -> dict[str, torch.Tensor]:
        """The task's validation-only ground truth (empty for tasks without one)."""
        gt = getattr(self.base, "ground_truth", None)
        return gt() if callable(gt) else {}

    def sanitize(self, keyposes: KeyPoses, *, on_invalid: str = "raise") -> tuple[KeyPoses, torch.Tensor, torch.Tensor]:
        """Check key poses ``[num_envs, S]``; return ``(safe key poses, valid [B], within_reach [B])``.

        Invalid sequences (NaN, non-unit quaternion, gripper outside [0, 1],
        position outside the workspace) raise :class:`InvalidKeyPoseError` with
        ``on_invalid="raise"``; with ``"flag"`` they are replaced by the current
        TCP pose (the robot holds still) and marked invalid.
        """
        if on_invalid not in ("raise", "flag"):
            raise ValueError("on_invalid must be 'raise' or 'flag'")
        kp = keyposes.to(self.device) if keyposes.device != self.device else keyposes
        if kp.batch_dims != 2 or kp.shape[0] != self.num_envs:
            raise ValueError(f"expected key poses of batch shape [{self.num_envs}, stages], got {list(kp.shape)}")
        problems = kp.problems(bounds=self.workspace)
        for i, p in enumerate(problems):
            if p and on_invalid == "raise":
                raise InvalidKeyPoseError(f"env {i}: " + "; ".join(p))
        valid = torch.tensor([not p for p in problems], dtype=torch.bool, device=self.device)
        safe = kp.to_action().clone()
        tcp_p, tcp_q = self._tcp()
        hold = torch.cat([tcp_p, tcp_q, torch.full_like(tcp_p[:, :1], OPEN)], -1)
        safe[~valid] = hold[:, None].expand(-1, kp.shape[1], -1)[~valid]
        safe_kp = KeyPoses.from_action(safe)
        return safe_kp, valid, self.reachable(safe_kp) & valid

    def run_stage(self, position: torch.Tensor, quaternion: torch.Tensor, gripper: torch.Tensor,
                  prev_gripper: torch.Tensor, active: torch.Tensor) -> dict[str, torch.Tensor]:
        """Move to one key pose ``[B]`` (gripper held at ``prev_gripper``), then set ``gripper``.

        Returns ``reached``, ``ik_ok``, ``pos_error``, ``rot_error``, ``steps`` and
        ``grasped`` (the gripper closed here and its fingers stopped on something).
        """
        res = self._stage(position, quaternion, prev_gripper, gripper, active)
        closing = (gripper < 0.5) & (prev_gripper > 0.5)
        fingers = self.base.agent.robot.get_qpos()[:, -2:].sum(-1).to(self.device)
        res["grasped"] = closing & (fingers > 0.004)
        return res

    def validation_record(self, gt_before: dict[str, torch.Tensor]) -> dict:
        """Validation-only keys: joint values before / after, limits, and the change per joint."""
        gt_after = self.ground_truth()
        if not gt_after:
            return {}
        delta = joint_change(gt_after["object_qpos"], gt_before["object_qpos"], gt_after["object_qlimits"],
                             gt_after["object_dof_mask"])
        return {keys.GT_QPOS_BEFORE: gt_before["object_qpos"], keys.GT_QPOS: gt_after["object_qpos"],
                keys.GT_QLIMITS: gt_after["object_qlimits"], keys.GT_DOF_MASK: gt_after["object_dof_mask"],
                keys.GT_DELTA: delta}

    def execute(self, keyposes: KeyPoses, *, on_invalid: str = "raise", capture: bool = True,
                obs_init: TensorDict | None = None) -> TensorDict:
        """Execute ``keyposes`` (batch ``[num_envs, 4]``) and return the trajectory record.

        Args:
            keyposes: world-frame key poses, one sequence per parallel env.
            on_invalid: ``"raise"`` (default) raises :class:`InvalidKeyPoseError`
                naming the problem; ``"flag"`` skips the invalid sequences (the
                robot holds still) and marks them ``("primitive", "valid") = False``.
            capture: render O_init, O_i and O_final (False: physics only).
            obs_init: an O_init already captured in this state (skips one capture).

        Returns:
            A TensorDict ``[num_envs]`` with ``"action"`` ``[4, 8]``;
            ``"obs_init"``, ``"obs_final"`` (camera keys, robot hidden) and
            ``"obs_keyposes"`` (camera keys ``[4, V, ...]``) when capturing;
            ``("primitive", k)`` for ``valid``, ``within_reach``, ``reached`` ``[4]``,
            ``ik_ok`` ``[4]`` (every waypoint had an IK solution inside the joint limits),
            ``pos_error`` ``[4]``, ``rot_error`` ``[4]``, ``steps`` ``[4]``,
            ``grasped`` (fingers stopped on something when the gripper closed);
            and, validation only, the object's joint values before and after.
        """
        if keyposes.batch_dims != 2 or keyposes.shape[-1] != NUM_STAGES:
            raise ValueError(f"expected key poses of batch shape [{self.num_envs}, {NUM_STAGES}], "
                             f"got {list(keyposes.shape)}")
        kp, valid, within_reach = self.sanitize(keyposes, on_invalid=on_invalid)
        out = TensorDict({keys.ACTION: kp.to_action()}, batch_size=[self.num_envs], device=self.device)
        gt_before = self.ground_truth()
        if capture:
            out.set(keys.OBS_INIT, obs_init if obs_init is not None else self.capture(hide_robot=True))
        per_stage, obs = [], []
        grip_prev = torch.full((self.num_envs,), OPEN, device=self.device)
        for s in range(NUM_STAGES):
            per_stage.append(self.run_stage(kp.position[:, s], kp.quaternion[:, s], kp.gripper[:, s], grip_prev, valid))
            grip_prev = kp.gripper[:, s]
            if capture:
                obs.append(self.capture(hide_robot=False))
        if capture:
            out.set(keys.OBS_KEYPOSES, torch.stack(obs, 1))
            out.set(keys.OBS_FINAL, self.capture(hide_robot=True))
        prim = {k: torch.stack([r[k].to(self.device) for r in per_stage], 1) for k in per_stage[0] if k != "grasped"}
        prim.update(valid=valid, within_reach=within_reach,
                    grasped=torch.stack([r["grasped"] for r in per_stage], 1).any(1))
        for k, v in prim.items():
            out.set((keys.PRIMITIVE, k), v)
        for k, v in self.validation_record(gt_before).items():
            out.set(k, v)
        return out

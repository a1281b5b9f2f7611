"""The ManiSkill3 task of ActAIM2: a Panda facing one articulated object."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.ground import build_ground
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Articulation
from mani_skill.utils.structs.types import GPUMemoryConfig, SimConfig

from .objects import ArticulatedObjectAsset, resolve_object

ENV_ID = "ActAIM2-Articulated-v1"

#: Panda joint positions of the home pose: the hand tucked in front of the base,
#: clear of a half-open object placed at the default stand-off.
HOME_QPOS = np.array([0.0, -1.0, 0.0, -2.7, 0.0, 1.7, math.pi / 4, 0.04, 0.04])

#: Joint friction and viscous damping applied to every object joint, so that a
#: half-open part stays where it is put but yields to the robot.
JOINT_FRICTION = {"revolute": 0.15, "prismatic": 0.15}
JOINT_DAMPING = {"revolute": 1.0, "prismatic": 5.0}

#: Density (kg/m^3) that gives an object's links their mass and inertia where its URDF has no
#: ``<inertial>`` (the procedural objects; an asset's own inertials are kept): a hollow door's, not
#: SAPIEN's default 1000 (why: docs/experiments/collection.md).
OBJECT_DENSITY = 300.0


def joint_change(qpos: torch.Tensor, reference: torch.Tensor, limits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Signed ``(qpos - reference) / range`` per joint, 0 on padded joints (``mask`` False). Validation only."""
    rng = (limits[..., 1] - limits[..., 0]).clamp_min(1e-9)
    frac = (qpos - reference) / rng
    return torch.where(mask, frac, torch.zeros_like(frac))


@dataclass(frozen=True)
class Placement:
    """Where an object stands in the world: its root position and the plinth under it."""

    position: tuple[float, float, float]
    plinth_height: float
    footprint: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax of the object (world)
    bounds: np.ndarray  # world bounds at the middle configuration, [2, 3]


def place_object(asset: ArticulatedObjectAsset, *, standoff: float = 0.42, target_height: float = 0.65,
                 max_lift: float = 0.6) -> Placement:
    """Choose a world pose for ``asset`` in front of a Panda at the origin facing +x.

    The object (front towards -x) is put so that its closest point at the
    middle configuration is ``standoff`` metres ahead of the robot base, centred
    on ``y = 0``, and lifted on a plinth when its movable parts sit lower than
    ``target_height``: a Panda at the origin reaches a handle with a horizontal
    approach only between about 0.5 and 0.9 m above its base.
    """
    mid = asset.middle_qpos()
    bounds = asset.bounds(mid)
    link_bounds = asset.link_bounds(mid)
    movable_links = [j.child for j in asset.joints if j.child in link_bounds]
    centres = [link_bounds[name].mean(0)[2] for name in movable_links] or [bounds.mean(0)[2]]
    lift = float(np.clip(target_height - float(np.mean(centres)), 0.0, max_lift))
    lift = lift if lift > 0.01 else 0.0
    x = standoff - bounds[0, 0]
    y = -0.5 * (bounds[0, 1] + bounds[1, 1])
    z = lift - bounds[0, 2]
    closed = asset.bounds()
    footprint = (closed[0, 0] + x, closed[1, 0] + x, closed[0, 1] + y, closed[1, 1] + y)
    world = bounds + np.array([x, y, z])
    return Placement((float(x), float(y), float(z)), lift, footprint, world)


def object_workspace_bounds(assets, placements, *, margin: float = 0.1) -> torch.Tensor:
    """``[2, 3]`` world box around placed objects over their whole range of motion, plus ``margin``."""
    boxes = []
    for asset, placement in zip(assets, placements, strict=True):
        offset = np.asarray(placement.position)
        for pick in ("lower", "middle", "upper"):
            q = {j.name: getattr(j, pick) for j in asset.joints}
            boxes.append(asset.bounds(q) + offset)
    b = np.stack(boxes)
    lo, hi = b[:, 0].min(0) - margin, b[:, 1].max(0) + margin
    lo[2] = max(lo[2], -0.01)
    return torch.tensor(np.stack([lo, hi]), dtype=torch.float32)


def workspace_bounds_of(obj, *, margin: float = 0.1) -> torch.Tensor:
    """The task's :meth:`~ActAIM2ArticulatedEnv.workspace_bounds` for an object spec (at the default
    standoff), without building a scene."""
    asset = resolve_object(obj)
    return object_workspace_bounds([asset], [place_object(asset)], margin=margin)


def camera_poses(bounds: np.ndarray, *, num_cameras: int = 5, fov: float = 1.0) -> list[sapien.Pose]:
    """Poses of cameras that encircle an object with world ``bounds``.

    ``num_cameras - 1`` cameras stand on a ring around the object, 30 degrees up, at azimuths spread
    over the front half and the sides, where the robot works, and the last one looks down from above.
    Each is far enough to see the whole object with field of view ``fov`` (radians).
    """
    if num_cameras < 1:
        raise ValueError(f"num_cameras must be >= 1, got {num_cameras}")
    centre = bounds.mean(0)
    radius_obj = 0.5 * float(np.linalg.norm(bounds[1] - bounds[0]))
    dist = max(0.7, 0.95 * radius_obj / math.sin(fov / 2))
    n_ring = num_cameras - 1 if num_cameras > 1 else 1
    # 180 deg faces the robot side (-x). Spread from front-left to front-right through the sides.
    azimuths_deg = [180.0] if n_ring == 1 else list(np.linspace(180 - 110, 180 + 110, n_ring))
    poses = []
    el = math.radians(30.0)
    for az in azimuths_deg:
        a = math.radians(az)
        eye = centre + dist * np.array([math.cos(el) * math.cos(a), math.cos(el) * math.sin(a), math.sin(el)])
        poses.append(sapien_utils.look_at(eye=eye.tolist(), target=centre.tolist()))
    if num_cameras > 1:
        eye = centre + np.array([-0.25 * dist, 0.0, dist])
        poses.append(sapien_utils.look_at(eye=eye.tolist(), target=centre.tolist()))
    return poses


@register_env(ENV_ID, max_episode_steps=200)
class ActAIM2ArticulatedEnv(BaseEnv):
    """**Task Description:**
    A Franka Panda faces one articulated object (a faucet, table, storage furniture,
    door, refrigerator or switch; procedural or PartNet-Mobility) and may move any of
    its parts. There is no goal: ActAIM2 discovers the interaction modes itself. Five
    RGB-D cameras (four on a ring around the object, one above) observe the scene.

    **Randomizations:**
    - None by default: every joint of the object starts at the middle of its range
      (half-open) and the robot starts in its home pose. ``robot_init_qpos_noise``
      perturbs the arm's initial joints.

    **Success Conditions:**
    - No task success is defined. For validation only, ``evaluate()`` reports the
      largest joint displacement as a fraction of the joint's range
      (``max_joint_change``), and ``moved`` when it reaches ``success_threshold``
      (0.3 by default). These come from ground truth and are never part of the
      observation.

    Args:
        object: a procedural ``"category:index"``, a PartNet-Mobility folder, an
            :class:`~actaim2.envs.objects.ArticulatedObjectAsset`, or a list of them
            (parallel env ``i`` gets entry ``i % len(list)``; GPU sim only).
        num_cameras: cameras around the object (default 5: four on a ring and one above).
        camera_width, camera_height: image size of each camera.
        camera_fov: vertical field of view (radians).
        standoff: distance from the robot base to the object's closest point (m).
        success_threshold: joint change (fraction of range) that counts as "moved".
        robot_init_qpos_noise: noise on the Panda's initial joint positions.
        object_density: kg/m^3 for the object's links that have no ``<inertial>``
            (default :data:`OBJECT_DENSITY`).

    Examples:
        >>> import gymnasium as gym
        >>> import actaim2.envs.task  # registers the task
        >>> env = gym.make("ActAIM2-Articulated-v1", object="storage_furniture:0",
        ...                obs_mode="rgbd", camera_width=64, camera_height=64)  # doctest: +SKIP
        >>> obs, _ = env.reset(seed=0)  # doctest: +SKIP
    """

    SUPPORTED_ROBOTS = ["panda"]
    SUPPORTED_REWARD_MODES = ("none",)
    agent: Panda

    def __init__(self, *args, object="storage_furniture:0", robot_uids="panda", num_cameras: int = 5,
                 camera_width: int = 128, camera_height: int = 128, camera_fov: float = 1.0,
                 standoff: float = 0.42, success_threshold: float = 0.3,
                 robot_init_qpos_noise: float = 0.0, object_density: float = OBJECT_DENSITY,
                 reward_mode: str = "none", **kwargs):
        if not object_density > 0:
            raise ValueError(f"object_density must be positive (kg/m^3), got {object_density}")
        specs = list(object) if isinstance(object, (list, tuple)) else [object]
        if not specs:
            raise ValueError("object: give at least one object")
        self.assets = [resolve_object(s) for s in specs]
        self.placements = [place_object(a, standoff=standoff) for a in self.assets]
        self.num_cameras = int(num_cameras)
        self.camera_width, self.camera_height = int(camera_width), int(camera_height)
        self.camera_fov = float(camera_fov)
        self.success_threshold = float(success_threshold)
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.object_density = float(object_density)
        self._robot_render_bodies = None
        super().__init__(*args, robot_uids=robot_uids, reward_mode=reward_mode, **kwargs)

    # --- configuration ------------------------------------------------------------------
    @property
    def _default_sim_config(self):
        return SimConfig(spacing=8, gpu_memory_config=GPUMemoryConfig(
            max_rigid_contact_count=2**21, max_rigid_patch_count=2**19))

    @property
    def _scene_bounds(self) -> np.ndarray:
        b = np.stack([p.bounds for p in self.placements])
        return np.stack([b[:, 0].min(0), b[:, 1].max(0)])

    @property
    def camera_names(self) -> list[str]:
        return [f"cam{i}" for i in range(self.num_cameras)]

    @property
    def _default_sensor_configs(self):
        poses = camera_poses(self._scene_bounds, num_cameras=self.num_cameras, fov=self.camera_fov)
        return [CameraConfig(name, pose=pose, width=self.camera_width, height=self.camera_height,
                             fov=self.camera_fov, near=0.01, far=10.0)
                for name, pose in zip(self.camera_names, poses, strict=False)]

    @property
    def _default_human_render_camera_configs(self):
        centre = self._scene_bounds.mean(0)
        pose = sapien_utils.look_at(eye=(centre + np.array([-1.6, -1.2, 1.1])).tolist(), target=centre.tolist())
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1.0, near=0.01, far=20)

    # --- scene --------------------------------------------------------------------------
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[0, 0, 0]))

    def _load_scene(self, options: dict):
        self.ground = build_ground(self.scene)
        built: list[Articulation] = []
        for i in range(self.num_envs):
            asset, placement = self.assets[i % len(self.assets)], self.placements[i % len(self.assets)]
            loader = self.scene.create_urdf_loader()
            loader.fix_root_link = True
            loader.scale = asset.scale
            loader.set_density(self.object_density)
            parsed = loader.parse(str(asset.urdf_path))
            builders = parsed["articulation_builders"]
            if len(builders) != 1:
                raise ValueError(f"{asset.urdf_path}: expected one articulation, found {len(builders)}")
            builder = builders[0]
            builder.set_scene_idxs([i])
            builder.initial_pose = sapien.Pose(p=list(placement.position))
            built.append(builder.build(name=f"object-{i}"))
            if placement.plinth_height > 0:
                x0, x1, y0, y1 = placement.footprint
                half = [(x1 - x0) / 2, (y1 - y0) / 2, placement.plinth_height / 2]
                pb = self.scene.create_actor_builder()
                pb.add_box_collision(half_size=half)
                pb.add_box_visual(half_size=half, material=sapien.render.RenderMaterial(
                    base_color=[0.45, 0.45, 0.47, 1.0]))
                pb.set_scene_idxs([i])
                pb.initial_pose = sapien.Pose(p=[(x0 + x1) / 2, (y0 + y1) / 2, placement.plinth_height / 2])
                pb.build_static(name=f"plinth-{i}")
        self.object = Articulation.merge(built, name="object") if len(built) > 1 else built[0]
        for joint in self.object.active_joints:
            kind = "prismatic" if joint.type[0] == "prismatic" else "revolute"
            joint.set_friction(JOINT_FRICTION[kind])
            joint.set_drive_properties(stiffness=0.0, damping=JOINT_DAMPING[kind])

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            qpos = torch.as_tensor(HOME_QPOS, dtype=torch.float32).repeat(b, 1)
            if self.robot_init_qpos_noise > 0:
                qpos[:, :7] += torch.randn((b, 7)) * self.robot_init_qpos_noise
            self.agent.reset(qpos)
            self.agent.robot.set_pose(sapien.Pose())
            limits = self.object.get_qlimits()[env_idx]
            mid = self._middle_qpos(limits)
            self.object.set_qpos(mid)
            self.object.set_qvel(torch.zeros_like(mid))
            if self.gpu_sim_enabled:
                self.scene._gpu_apply_all()
                self.scene.px.gpu_update_articulation_kinematics()
                self.scene.px.step()
                self.scene._gpu_fetch_all()
            if not hasattr(self, "_initial_object_qpos"):
                self._initial_object_qpos = torch.zeros_like(self.object.qpos)
            self._initial_object_qpos[env_idx] = mid

    @staticmethod
    def _middle_qpos(limits: torch.Tensor) -> torch.Tensor:
        lo, hi = limits[..., 0], limits[..., 1]
        finite = torch.isfinite(lo) & torch.isfinite(hi)
        return torch.where(finite, 0.5 * (lo + hi), torch.zeros_like(lo))

    # --- observation --------------------------------------------------------------------
    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp.pose.raw_pose)

    def evaluate(self):
        change = self.joint_change_fraction()
        return dict(max_joint_change=change.max(dim=-1).values,
                    moved=change.max(dim=-1).values >= self.success_threshold)

    # --- validation-only ground truth ---------------------------------------------------
    def ground_truth(self) -> dict[str, torch.Tensor]:
        """Joint values and limits of the object: for validation code only, never for a policy.

        Returns ``object_qpos`` ``[B, dof]``, ``object_qlimits`` ``[B, dof, 2]``,
        ``object_initial_qpos`` ``[B, dof]`` and ``object_dof_mask`` ``[B, dof]``
        (False on the padding of objects with fewer joints than the largest).
        """
        limits = self.object.get_qlimits()
        mask = torch.isfinite(limits[..., 0]) & (limits[..., 1] > limits[..., 0])
        return dict(object_qpos=self.object.qpos.clone(), object_qlimits=limits.clone(),
                    object_initial_qpos=self._initial_object_qpos.clone(), object_dof_mask=mask)

    def joint_change_fraction(self) -> torch.Tensor:
        """``|q - q_initial| / range`` per object joint, ``[B, dof]`` (0 on padding). Validation only."""
        gt = self.ground_truth()
        return joint_change(gt["object_qpos"], gt["object_initial_qpos"], gt["object_qlimits"],
                            gt["object_dof_mask"]).abs()

    # --- workspace ----------------------------------------------------------------------
    def workspace_bounds(self, margin: float = 0.1) -> torch.Tensor:
        """``[2, 3]`` world box around the object over its whole range of motion, plus ``margin``.

        Derived from the object's geometry (as a crop to the object would be), not
        from its current joint values.
        """
        return object_workspace_bounds(self.assets, self.placements, margin=margin)

    # --- robot-hidden capture -----------------------------------------------------------
    def _robot_bodies(self):
        if self._robot_render_bodies is None:
            bodies = []
            for link in self.agent.robot.links:
                for obj in link._objs:
                    comp = obj.entity.find_component_by_type(sapien.render.RenderBodyComponent)
                    if comp is not None:
                        bodies.append(comp)
            self._robot_render_bodies = bodies
        return self._robot_render_bodies

    def set_robot_visible(self, visible: bool) -> None:
        """Show or hide every render body of the robot (visibility 1 or 0)."""
        for comp in self._robot_bodies():
            comp.visibility = 1.0 if visible else 0.0

    def capture_sensors(self, *, hide_robot: bool = False) -> dict:
        """Render every camera now and return ManiSkill's ``{"sensor_data", "sensor_param"}``.

        Works in any ``obs_mode`` (with ``"state"`` nothing is rendered on
        ``step``, so images are paid for only where they are captured). With
        ``hide_robot=True`` the robot is invisible in the images (O_init /
        O_final of a trajectory); its physics is untouched. Segmentation is
        captured where ``obs_mode`` asks for it.

        Hiding sets ``visibility = 0`` on every render body of the robot's links
        (well under a millisecond on the CPU renderer). On the GPU sim's batched
        renderer this path has not been verified yet.
        """
        from mani_skill.sensors.camera import Camera

        segmentation = bool(getattr(getattr(self.obs_mode_struct, "visual", None), "segmentation", False))
        if hide_robot:
            self.set_robot_visible(False)
        try:
            self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
            self.capture_sensor_data()
            data = {name: sensor.get_obs(rgb=True, depth=True, position=False, segmentation=segmentation)
                    for name, sensor in self.scene.sensors.items() if isinstance(sensor, Camera)}
            if self.backend.render_device.is_cuda():
                torch.cuda.synchronize()
        finally:
            if hide_robot:
                self.set_robot_visible(True)
        return dict(sensor_data=data, sensor_param=self.get_sensor_params())

    def _clear(self):
        self._robot_render_bodies = None
        super()._clear()

"""Every TensorDict key that actaim2 reads or writes, in one place.

Modules, transforms and collectors import their keys from here instead of
spelling strings, so that one schema holds across the package. Nested keys are
tuples, as in torchrl.

Observation layout (what a policy may read), for an env with batch size ``B``
and ``V`` cameras of ``H x W`` pixels:

=====================  ==========================  ========  =========================================
key                    shape                       dtype     meaning
=====================  ==========================  ========  =========================================
``RGB``                ``[B, V, H, W, 3]``         uint8     colour images
``DEPTH``              ``[B, V, H, W, 1]``         float32   depth along the optical axis, metres
``SEGMENTATION``       ``[B, V, H, W, 1]``         int32     per-pixel actor / link id (optional)
``INTRINSICS``         ``[B, V, 3, 3]``            float32   OpenCV pinhole intrinsics
``EXTRINSICS``         ``[B, V, 3, 4]``            float32   world -> camera, OpenCV convention
``CAM2WORLD``          ``[B, V, 4, 4]``            float32   camera -> world, OpenCV convention
``AGENT_QPOS``         ``[B, dof]``                float32   robot joint positions (proprioception)
``AGENT_QVEL``         ``[B, dof]``                float32   robot joint velocities
``TCP_POSE``           ``[B, 7]``                  float32   tool-centre pose, xyz + wxyz quaternion
``STATE``              ``[B, n]``                  float32   flat state for ``obs_mode="state"`` envs
=====================  ==========================  ========  =========================================

Validation-only entries live under the ``VALIDATION`` prefix. They carry the
object's ground-truth joint values and limits so that tests and evaluation can
score an outcome. No sampler, success filter or model may list a
``VALIDATION`` key among its ``in_keys``; :func:`assert_no_validation_keys`
checks that.
"""

from __future__ import annotations

from collections.abc import Iterable

NestedKey = str | tuple[str, ...]

# --- observation --------------------------------------------------------------------------
RGB = "rgb"
DEPTH = "depth"
SEGMENTATION = "segmentation"
INTRINSICS = "intrinsics"
EXTRINSICS = "extrinsics"
CAM2WORLD = "cam2world"
AGENT_QPOS = ("agent", "qpos")
AGENT_QVEL = ("agent", "qvel")
TCP_POSE = ("extra", "tcp_pose")
STATE = "observation"

# --- derived observations (actaim2.envs.transforms) -----------------------------------------
POINTS = "points"               # [B, N, 3] float32, fused world-frame point cloud
POINT_COLORS = "point_colors"   # [B, N, 3] float32 in [0, 1]
POINT_MASK = "point_mask"       # [B, N] bool
ORTHO_VIEWS = "ortho_views"     # [B, V, 10, S, S] float32, RVT-style virtual views

#: The camera keys that an observation with images always carries.
CAMERA_KEYS: tuple[str, ...] = (RGB, DEPTH, INTRINSICS, EXTRINSICS, CAM2WORLD)

# --- robot-hidden captures (O_init / O_final of a trajectory) -------------------------------
OBS_INIT = "obs_init"
OBS_FINAL = "obs_final"
OBS_KEYPOSES = "obs_keyposes"  # O_i at each key pose, camera keys with a stage dim [B, 4, V, ...]

# --- key-pose primitive (actaim2.envs.primitive) ------------------------------------------
PRIMITIVE = "primitive"  # ("primitive", k): valid, reachable, reached, pos_error, rot_error, steps, grasped
STAGE = "stage"          # [B] int, the next key pose to execute (stepwise env)
SAMPLER_GRASP_FOUND = ("sampler", "grasp_found")  # [B] bool, the grasp heuristic found a handle
SAMPLER_ID = ("sampler", "id")  # [B] long, which sampler wrote the action: an index into SAMPLER_NAMES
SAMPLER_REVERSED = ("sampler", "reversed")  # [B] bool, a GMM draw that reverses a found move (see GMMAdaptiveSampler)
SAMPLER_NAMES: tuple[str, ...] = ("random", "grasp", "gmm")

# --- models (actaim2.modules) ---------------------------------------------------------------
OBS_FEATURES = "obs_features"              # [B, V, D_o] frozen-encoder features of O_init, per view
TASK_EMBEDDING = "task_embedding"          # [B, V, D_e] z = E(O_init) - E(O_final), per view
GENERATED_EMBEDDING = "generated_embedding"  # [B, V, D_e] the mode selector's decoded embedding
CLUSTER = "cluster"                        # [B] long, the chosen / assigned cluster
MODE_SELECTOR = "mode_selector"            # (MODE_SELECTOR, k): latents and q(c | x, y, O) of the CGMVAE
SAMPLE_WEIGHT = "sample_weight"            # [N] float, a training sample's relative chance of being drawn (trainers.fit)
ACTION_PREDICTOR = "action_predictor"      # (ACTION_PREDICTOR, k): heatmap / rotation / gripper logits

# --- action / env bookkeeping (torchrl's names) ---------------------------------------------
ACTION = "action"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"              # [B] bool, the visual success filter's verdict
SUCCESS_SCORE = "success_score"  # [B] float, size of the task embedding
CHANGE_MASK = "change_mask"      # [B, V, g, g] bool, where O_init and O_final differ (see ChangeMask)
CHANGE_DEPTH = "change_depth"    # [B] float, net depth change where it changed (> 0: away from the cameras)
CHANGE_DISPLACEMENT = "change_displacement"  # [B] float, how far the surface seen before moved, in 3D, metres

# --- validation only: ground truth that no policy, sampler or filter may read --------------
VALIDATION = "validation"
GT_QPOS = (VALIDATION, "object_qpos")
GT_QLIMITS = (VALIDATION, "object_qlimits")
GT_INITIAL_QPOS = (VALIDATION, "object_initial_qpos")
GT_QPOS_BEFORE = (VALIDATION, "object_qpos_before")  # at the start of a trajectory
GT_DELTA = (VALIDATION, "object_delta")              # (after - before) / range, per joint
GT_DOF_MASK = (VALIDATION, "object_dof_mask")


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def is_validation_key(key: NestedKey) -> bool:
    """Return True when ``key`` lies under the validation-only prefix.

    Examples:
        >>> is_validation_key(("validation", "object_qpos"))
        True
        >>> is_validation_key("rgb")
        False
    """
    return _as_tuple(key)[0] == VALIDATION


def assert_no_validation_keys(in_keys: Iterable[NestedKey], *, owner: str = "module") -> None:
    """Raise ``ValueError`` if any of ``in_keys`` is a validation-only key.

    Samplers, filters and models call this on their ``in_keys`` so that ground
    truth can never leak into what they compute.

    Examples:
        >>> assert_no_validation_keys(["rgb", ("agent", "qpos")])
        >>> assert_no_validation_keys([("validation", "object_qpos")], owner="MySampler")
        Traceback (most recent call last):
        ...
        ValueError: MySampler lists the validation-only key ('validation', 'object_qpos') among its in_keys; ground truth is for evaluation code only.
    """
    for key in in_keys:
        if is_validation_key(key):
            raise ValueError(
                f"{owner} lists the validation-only key {_as_tuple(key)!r} among its in_keys; "
                "ground truth is for evaluation code only."
            )

"""
Objects, the ManiSkill task and the torchrl env
===============================================

This tutorial builds a procedural articulated object, loads it into the ManiSkill3 task
``ActAIM2-Articulated-v1`` through actaim2's native torchrl env, and looks at what a policy
sees: five RGB-D views with camera intrinsics and extrinsics. Ground truth (the object's joint
values) is kept under the ``"validation"`` prefix, which no policy reads.
"""

# %%
# Procedural objects
# ------------------
# Six categories, eight deterministic instances each, written in the PartNet-Mobility folder
# format so that one loader serves them and the real dataset.
import os
from pathlib import Path

from actaim2 import keys
from actaim2.envs import CATEGORIES, procedural_object

SMALL = os.environ.get("ACTAIM2_DOCS_SMALL") == "1"
OUT = Path(os.environ.get("ACTAIM2_DOCS_OUT", "outputs/docs"))
OUT.mkdir(parents=True, exist_ok=True)

for category in CATEGORIES:
    asset = procedural_object(category, 1)
    print(f"{asset.name:24s}", [(j.name, j.type, round(j.lower, 2), round(j.upper, 2)) for j in asset.joints])

# %%
# The torchrl env
# ---------------
# ``ManiSkillEnv`` wraps any ManiSkill3 env id. Every joint of the object starts half-open.
from torchrl.envs.utils import check_env_specs

from actaim2.envs import ManiSkillEnv

size = 64 if SMALL else 128
env = ManiSkillEnv("ActAIM2-Articulated-v1", object="refrigerator:1", obs_mode="rgbd",
                   camera_width=size, camera_height=size)
check_env_specs(env)
td = env.reset()
print("rgb", tuple(td[keys.RGB].shape), "depth", tuple(td[keys.DEPTH].shape))
print("joint values (validation only):", td[keys.GT_QPOS])

# %%
# Robot-hidden captures
# ---------------------
# O_init and O_final of a trajectory are captured with the robot hidden.
from actaim2.envs.render import contact_sheet, depth_to_image

hidden = env.capture(hide_robot=True)[0]
rows = [list(td[keys.RGB][0].numpy()), list(hidden[keys.RGB].numpy()),
        [depth_to_image(d) for d in hidden[keys.DEPTH].numpy()]]
sheet = contact_sheet(rows, labels=["with robot", "robot hidden", "depth"], col_labels=env.camera_names)
sheet.save(OUT / "01_views.png")
print("wrote", OUT / "01_views.png")

# %%
# A short rollout with random actions
# -----------------------------------
rollout = env.rollout(3 if SMALL else 20)
print(rollout)
env.close()

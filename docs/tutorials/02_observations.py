"""
Multi-view observations: fused point cloud and orthographic views
=================================================================

The action predictor does not look at the five camera images directly: like RVT, it looks at
*virtual* orthographic views (top, front, back, left, right) rendered from one fused point
cloud. Both steps are torchrl transforms, so they work inside an env and offline on stored data.
"""

# %%
import os
from pathlib import Path

from torchrl.envs import Compose, TransformedEnv

from actaim2 import keys
from actaim2.envs import FusedPointCloud, ManiSkillEnv, OrthographicViews, OrthoViews
from actaim2.envs.render import ortho_views_image

SMALL = os.environ.get("ACTAIM2_DOCS_SMALL") == "1"
OUT = Path(os.environ.get("ACTAIM2_DOCS_OUT", "outputs/docs"))
OUT.mkdir(parents=True, exist_ok=True)

base = ManiSkillEnv("ActAIM2-Articulated-v1", object="storage_furniture:2", obs_mode="rgbd",
                    camera_width=64 if SMALL else 128, camera_height=64 if SMALL else 128)
bounds = base.base_env.workspace_bounds()  # a box around the object over its range of motion
views = OrthoViews.from_bounds(bounds, image_size=32 if SMALL else 64)
env = TransformedEnv(base, Compose(FusedPointCloud(num_points=4096 if SMALL else 16384, bounds=bounds),
                                   OrthographicViews(views)))
td = env.reset()
print("points", tuple(td[keys.POINTS].shape), "views", tuple(td[keys.ORTHO_VIEWS].shape))

# %%
# The five virtual views of the observation, RGB above and depth below.
ortho_views_image(td[keys.ORTHO_VIEWS][0], names=views.views).save(OUT / "02_ortho_views.png")
print("wrote", OUT / "02_ortho_views.png")

# %%
# Pixels and 3D points map both ways: a point's pixel in every view, and back.

point = bounds.mean(0, keepdim=True)
pixels = views.point_to_pixel(point)           # [1, V, 2]
print("pixels of the workspace centre:", pixels[0].tolist())
print("triangulated back:", views.triangulate(pixels.floor() + 0.5)[0].tolist())
env.close()

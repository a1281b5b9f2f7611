"""
The two models: mode selector and action predictor
==================================================

The **mode selector** (a conditional Gaussian-mixture VAE) learns, without labels, clusters of
task embeddings given the initial observation, and generates an embedding for a chosen cluster.
It standardises its inputs and its output with the training data's statistics
(``ModeSelector.set_statistics``, which ``train_mode_selector`` calls): a small object's changes
(a faucet's) would otherwise be lost next to a cabinet's and next to the much larger features.
Beside its ELBO it trains a coverage term (``ModeSelectorLoss(coverage_weight=...)``): for an
observation seen with several embeddings (an object at its reset, rendered alike every time), the
clusters are matched to those embeddings so that each cluster generates one of them. The
synthetic observations below are all distinct, so the term has nothing to match there.
The **action predictor** (an RVT-style multi-view transformer) turns orthographic views and a
task embedding into a key pose. Both train here on synthetic data with known answers.
"""

# %%
import os
from pathlib import Path

import torch

from actaim2 import keys
from actaim2.evaluation import heatmap_figure, tsne_figure
from actaim2.modules.action_predictor import ActionPredictorConfig, synthetic_keypose_data
from actaim2.modules.mode_selector import ModeSelectorConfig, synthetic_modes
from actaim2.trainers import (
    TrainConfig,
    evaluate_action_predictor,
    evaluate_mode_selector,
    train_action_predictor,
    train_mode_selector,
)

SMALL = os.environ.get("ACTAIM2_DOCS_SMALL") == "1"
OUT = Path(os.environ.get("ACTAIM2_DOCS_OUT", "outputs/docs"))
OUT.mkdir(parents=True, exist_ok=True)
torch.manual_seed(0)

# %%
# Mode selector on a conditional mixture of three modes whose means depend on the observation.
data = synthetic_modes(600 if SMALL else 2000, num_views=3, obs_dim=8, embedding_dim=8)
cfg = ModeSelectorConfig(num_views=3, obs_dim=8, embedding_dim=8, num_clusters=3, hidden=64, x_dim=8, y_dim=8)
ms, _ = train_mode_selector(data, config=cfg, train=TrainConfig(steps=150 if SMALL else 1200, lr=2e-3, progress=False))
print("mode selector:", evaluate_mode_selector(ms, data))
gen = ms.generate_all(data[:100][keys.OBS_FEATURES]).detach()
tsne_figure(data[:300][keys.TASK_EMBEDDING], gen.flatten(0, 1), real_modes=data[:300][keys.VALIDATION, "mode"],
            real_clusters=ms.assign(data[:300]), generated_clusters=torch.arange(3).repeat(100),
            path=OUT / "03_tsne.png")

# %%
# Action predictor: two boxes per scene; the task embedding says which box to reach.
apc = ActionPredictorConfig(image_size=48, patch_size=8, dim=64, view_layers=1, joint_layers=2, cond_layers=1,
                            embedding_dim=16, workspace_center=[0.6, 0.0, 0.5], workspace_half_size=0.4)
kp_data = synthetic_keypose_data(32 if SMALL else 64, config=apc, scenes=2 if SMALL else 4)
ap, _ = train_action_predictor(kp_data, config=apc,
                               train=TrainConfig(steps=30 if SMALL else 500, batch_size=16, lr=5e-4, progress=False))
print("action predictor:", evaluate_action_predictor(ap, kp_data))
obs = kp_data[0]
codes = torch.stack([kp_data[kp_data[keys.VALIDATION, "code"] == c][0][keys.TASK_EMBEDDING] for c in (0, 1)])
heatmap_figure(ap, obs[keys.ORTHO_VIEWS], codes, path=OUT / "03_heatmaps.png", labels=["embedding A", "embedding B"])
print("wrote", OUT / "03_tsne.png", OUT / "03_heatmaps.png")

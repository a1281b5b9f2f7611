"""
Training on collected data and evaluating in closed loop
========================================================

From a collected dataset to the two models and a closed-loop comparison:

1. :func:`~actaim2.collectors.training_data.mode_selector_data` gives (E(O_init), z) of every
   success (``min_share=0.8``: only those whose change reaches 0.8 of the largest of their visual
   way, what ``PipelineConfig.large()`` trains on); the conditional GMVAE learns clusters of z
   given the observation;
2. :func:`~actaim2.collectors.training_data.action_predictor_data` renders the orthographic views
   the policy sees before each key pose; the action predictor learns a_i from them and z;
3. :class:`~actaim2.modules.policy.ActAIM2Policy` chains encoder, mode selector and action
   predictor into a stepwise torchrl policy, and
   :func:`~actaim2.evaluation.closed_loop.evaluate_methods` executes it per cluster, next to
   baselines, and scores success rate, modes found and the normalised entropy of the modes;
   :func:`~actaim2.evaluation.closed_loop.compare_methods` says, with a bootstrap interval, where
   ActAIM2 is ahead of a baseline, tied with it or behind it;
   :func:`~actaim2.evaluation.closed_loop.discovery_curve` tells how many episodes each method
   needed to find its modes (``modes_found`` counts what all of them found);
4. :func:`~actaim2.evaluation.visual.visual_metrics` judges the same episodes as the collection
   judged its trajectories, by the visual filter alone, what a user without ground truth can
   measure (:func:`~actaim2.pipeline.select_action_predictor` chooses among trainings of the
   action predictor that way).

:func:`actaim2.pipeline.run_pipeline` (``actaim2 pipeline`` / ``make demo``) runs all of it.
"""

# %%
import os
from pathlib import Path

from actaim2 import keys
from actaim2.collectors import CollectionConfig, IterativeCollector, RandomSampler
from actaim2.collectors.iterative import make_collection_env
from actaim2.collectors.training_data import action_predictor_data, mode_selector_data
from actaim2.evaluation.closed_loop import (
    compare_methods,
    evaluate_methods,
    markdown_tables,
    methods_figure,
)
from actaim2.evaluation.visual import EpisodeChange, visual_metrics
from actaim2.modules.action_predictor import ActionPredictorConfig
from actaim2.modules.encoders import MultiViewEncoder, make_image_encoder
from actaim2.modules.mode_selector import ModeSelectorConfig
from actaim2.modules.policy import ActAIM2Policy
from actaim2.trainers import (
    TrainConfig,
    evaluate_mode_selector,
    train_action_predictor,
    train_mode_selector,
)

SMALL = os.environ.get("ACTAIM2_DOCS_SMALL") == "1"
OUT = Path(os.environ.get("ACTAIM2_DOCS_OUT", "outputs/docs"))
OUT.mkdir(parents=True, exist_ok=True)
OBJ = "storage_furniture:2"
SIZE = 64 if SMALL else 128

# %%
# A small dataset (see the collection tutorial).
cfg = CollectionConfig(per_object=3 if SMALL else 20, round_size=3 if SMALL else 16, max_rounds=2 if SMALL else 4,
                       camera_size=SIZE, num_points=4096 if SMALL else 16384, threshold=0.0 if SMALL else None)
collector = IterativeCollector([OBJ], OUT / "05_data", cfg, progress=not SMALL)
collector.run()

# %%
# The mode selector on the successes' (E(O_init), z).
ms_data = mode_selector_data(collector.dataset)
V, D = ms_data[keys.OBS_FEATURES].shape[-2:]
K = 2 if SMALL else 4
ms, _ = train_mode_selector(ms_data, config=ModeSelectorConfig(num_views=V, obs_dim=D, embedding_dim=D, num_clusters=K),
                            train=TrainConfig(steps=40 if SMALL else 800, batch_size=64, progress=False))
print("mode selector:", evaluate_mode_selector(ms, ms_data))

# %%
# The action predictor on the key-pose samples (views of what the robot sees before each key pose).
apc = ActionPredictorConfig(embedding_dim=V * D, embedding_views=V, dim=32 if SMALL else 96, view_layers=1, joint_layers=2)
ap_data = action_predictor_data(collector.dataset, apc.ortho_views(), progress=not SMALL)
print("key-pose samples:", ap_data.shape, "views", tuple(ap_data[keys.ORTHO_VIEWS].shape[1:]))
ap, _ = train_action_predictor(ap_data, config=apc, train=TrainConfig(steps=10 if SMALL else 600, batch_size=8,
                                                                      lr=5e-4, progress=False))

# %%
# Closed loop: the policy per cluster against the random sampler, on the same object.
encoder = MultiViewEncoder(make_image_encoder("pixels"))
methods = {
    "actaim2": {"policy": ActAIM2Policy(ap, encoder, ms), "conditioned": True},
    "random": {"sampler": lambda env: RandomSampler(env.base_env.base_env.workspace_bounds(margin=0.05), seed=0)},
}
# visual=: each episode also keeps the visual filter's measures of O_init against O_final (robot hidden)
res = evaluate_methods([OBJ], methods, num_clusters=K, samples=1 if SMALL else 2, progress=not SMALL,
                       env_fn=lambda o: make_collection_env(o, camera_size=SIZE, stepwise=True),
                       visual=EpisodeChange(collector.embedder))
res.pop("frames")
# ActAIM2 minus the baseline on each metric, with a bootstrap interval over the episodes: with this
# few episodes a gap is mostly a tie (the verdict says so); markdown_tables prints it after the scores
res["comparison"] = compare_methods(res, "actaim2")
print(markdown_tables(res))
# the modes found in b episodes, expected over every choice of b of them: the figure's last panel
for name, r in res["overall"].items():
    print(f"{name}: modes found in 1..{len(r['discovery'])} episodes", r["discovery"])
print("wrote", methods_figure(res, OUT / "05_methods.png"))

# %%
# The same episodes judged without labels: each against the largest move of its part among them and
# the collected trajectories of the object (the collection's part rule). ``validation`` holds the
# share of episodes the filter judged as the ground truth has them.
judged = visual_metrics(res, reference={OBJ: collector.dataset.infos(object=OBJ)})
for name, v in judged["overall"].items():
    print(f"{name}: visual ssr {v['ssr']:.2f}, visual modes {v['modes']:.0f} of {v['modes_total']:.0f}, "
          f"agreement with the ground truth {v['validation']['agreement']}")

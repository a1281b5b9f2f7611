"""The whole ActAIM2 pipeline: collect, train both models (and the baselines' models), evaluate, report.

:func:`run_pipeline` is what ``make demo`` and ``actaim2 pipeline`` run. Each
stage writes into ``out`` and is skipped when its output is already there, so
an interrupted run resumes (collection itself resumes trajectory by
trajectory, and a model's training from its last checkpoint). The report,
``out/report.md``, holds the closed-loop table per category, the t-SNE of real
and generated task embeddings, the action predictor's heatmaps and a GIF of
each cluster's execution on one object.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from . import keys
from .robot import REACH


def check_view_size(size: int) -> int:
    """``action_predictor_view_size`` as the pipeline takes it (a positive multiple of 8: each view is cut
    into 8 x 8 patches), else ValueError."""
    if isinstance(size, bool) or not isinstance(size, int) or size < 8 or size % 8:
        raise ValueError(f"action_predictor_view_size must be a positive multiple of 8 (pixels), got {size!r}")
    return size


WORKSPACES = ("fixed", "data")


def check_workspace(workspace: str) -> str:
    """``workspace`` if it is one of :data:`WORKSPACES`; a ValueError that names them otherwise."""
    if workspace not in WORKSPACES:
        raise ValueError(f"action_predictor_workspace must be one of {WORKSPACES}, got {workspace!r}")
    return workspace


def check_mode_selector_decoder(decoder: str) -> str:
    """``decoder`` if :attr:`PipelineConfig.mode_selector_decoder` may be it (a ModeSelectorConfig decoder),
    else ValueError."""
    from .modules.mode_selector import DECODERS

    if decoder not in DECODERS:
        raise ValueError(f"mode_selector_decoder {decoder!r}: choose one of {DECODERS}")
    return decoder


def check_decoder_grid(decoder: str, grid: tuple[int, int, int] | None, *, encoder: str | None = None) -> None:
    """A ValueError where the ``"spatial"`` decoders would read features that are not an image grid (``grid``
    None: not the pixel encoder's; ``encoder``: its name, for the message)."""
    if decoder == "spatial" and grid is None:
        of = f" and encoder {encoder!r} gives none" if encoder else ""
        raise ValueError(f"mode_selector_decoder='spatial' needs features that are an image grid (the pixel "
                         f"encoder's){of}: use mode_selector_decoder='transformer' (and "
                         "action_predictor_embedding_pool=0) with another encoder")


def mode_selector_configs(cfg: PipelineConfig, views: int, obs_dim: int, embedding_dim: int, *,
                          grid: tuple[int, int, int] | None = None):
    """The CGMVAE's and the VQ-VAE's configs for a run: ``(ModeSelectorConfig, VQVAEConfig)``.

    ``cfg.mode_selector_decoder`` decides both decoders, so that the VQ-VAE stays the CGMVAE's comparison
    with all else alike: ``"transformer"`` gives each its decoder over the flattened features (the CGMVAE's
    transformer, the VQ-VAE's MLP), ``"spatial"`` both the convolutions over ``grid``, a view's features
    as an image (:attr:`~actaim2.modules.encoders.PixelEncoder.grid`; a ValueError without one).
    ``cfg.mode_selector_prior_latent`` is the CGMVAE's alone (the VQ-VAE has no latent y).
    """
    from .modules.mode_selector import ModeSelectorConfig
    from .modules.vqvae import VQVAEConfig

    check_mode_selector_decoder(cfg.mode_selector_decoder)
    check_decoder_grid(cfg.mode_selector_decoder, grid)
    spatial = cfg.mode_selector_decoder == "spatial"
    sizes = dict(num_views=views, obs_dim=obs_dim, embedding_dim=embedding_dim, num_clusters=cfg.clusters,
                 spatial_grid=grid if spatial else None)
    return (ModeSelectorConfig(**sizes, decoder="spatial" if spatial else "transformer",
                               prior_latent=bool(cfg.mode_selector_prior_latent)),
            VQVAEConfig(**sizes, decoder="spatial" if spatial else "mlp"))


def _trained(path: Path, steps: int) -> bool:
    """Whether the checkpoint at ``path`` has trained ``steps`` steps; one cut off before resumes from where it is."""
    from .training import checkpoint_step

    return checkpoint_step(path) >= steps


@dataclass
class PipelineConfig:
    """Sizes of a pipeline run (defaults: the CPU demo, about 16 minutes on 2 cores)."""

    objects: list = field(default_factory=lambda: ["storage_furniture:2", "storage_furniture:3", "faucet:1"])
    heldout: list = field(default_factory=lambda: ["storage_furniture:5", "faucet:5"])  # one per category
    # 24 successes per object (up to 48 attempts): with 12 (about 24 attempts) the collection missed modes that
    # 48 draws of a sampler find, and ActAIM2 generates only the modes in its data
    per_object: int = 24
    round_size: int = 12
    max_rounds: int = 4
    workers: int = 2
    camera_size: int = 128
    clusters: int = 8  # K of the CGMVAE, the VQ-VAE and the collection's GMM (the paper's 8)
    reach: float | None = REACH  # the random and grasp samplers' reach test, in collection and as baselines
    grasp_proposer: str = "antipodal"  # the grasp sampler's proposer, in collection and as a baseline
    samples: int = 1  # closed-loop episodes per cluster (K * samples per object and method)
    # the frozen image encoder of the task embeddings and the models' observation features (ENCODERS): the
    # filter scores with it and both mode selectors and the conditioned predictor read it. "vgg19" takes
    # ImageNet weights found locally (actaim2.weights) and is random-init without them
    encoder: str = "pixels"
    # the policies stretch their last key pose's move from the grasp by this (ActAIM2Policy's move_gain; 1.0: the
    # predictors' poses as they are). 1.3 raised ActAIM2's ssr on one demo's models (0.917 -> 0.958) and lowered it
    # on a large run's (0.938 -> 0.826: the stretched faucet turns went less far)
    move_gain: float = 1.0
    # the stages whose position the evaluated policies choose among the points of O_init's fused cloud, the best
    # by the action predictor's heatmaps (ActAIM2Policy's surface_stages; (): anywhere in the workspace)
    surface_stages: tuple = ()
    # which points those are (ActAIM2Policy's surface): "cloud", all of the cloud's; "handles", those of its
    # handle-like segments (handle_segments), all of them where it has none
    surface: str = "cloud"
    # the evaluated policies' initiation pose this far (metres) behind the reaching pose they estimate from O_init,
    # as the samplers place theirs (ActAIM2Policy's approach_distance; None: the predictor's own initiation pose)
    approach_distance: float | None = None
    # the evaluated policies' last move along the gripper's approach axis (ActAIM2Policy's move_along_approach)
    move_along_approach: bool = False
    # both mode selectors' steps: at 600 the faucet's two ways, 30 times smaller changes than a cabinet's, were
    # reconstructed no closer than their spread and three of its clusters generated 1.1-4.3 spreads off its data
    # (0.5-1.9 at 1200); ActAIM2's ssr 0.82 against 0.85 at 1200 (144 episodes on the same data and predictor)
    mode_selector_steps: int = 1200
    action_predictor_steps: int = 1500  # 500 underfits the demo's data: the conditioned policies lose half their ssr
    action_predictor_batch: int = 8
    action_predictor_dim: int = 96
    # the action predictors' orthographic views, in pixels a side over the 1 m workspace cube (a multiple of 8:
    # each view is cut into 8 x 8 patches), and the points of the fused cloud rendered into them
    action_predictor_view_size: int = 64
    action_predictor_view_points: int = 8192
    # where the action predictors' workspace cube (the views' 1 m cube) stands: "fixed", at
    # ActionPredictorConfig's default centre, or "data", moved as little as fits the training data's key poses
    # (fit_workspace_center). The heatmaps cannot point outside the cube, and in the six categories' data a
    # tenth of the manipulating poses lay outside the fixed one (door openings pulled 6 cm past its face). The
    # best of three trainings in the fitted cube scored less than the best of three in the fixed one, on the
    # training objects (ssr 0.61 against 0.71) and held out (0.32 against 0.57): fixed in every preset
    action_predictor_workspace: str = "fixed"
    # the conditioned action predictor trains on the real task embeddings and, on a copy of its samples, on the
    # mode selector's generations for each sample's assigned cluster (with_generated_embeddings), which is what the
    # policy feeds it; False: the real ones only. On six4's data (best of three trainings each) it raised ActAIM2's
    # training-object entropy from 0.51 to 0.75 and modes from 2.17 to 2.42, at ssr 0.71 -> 0.60, and held out
    # lost most of it (ssr 0.57 -> 0.26): off in every preset
    action_predictor_generated: bool = False
    # both action predictors train on samples moved, views and key pose together, by up to this many voxels
    # along each axis (train_action_predictor's shift, RandomViewShift; 0: as collected). On one two-instance
    # run, 4 lifted ActAIM2's held-out ssr from 0.33 to 0.54 and lowered its training objects' from 0.64 to 0.56;
    # 2, which categories() uses, lifted it to 0.47 and left the training objects at 0.63
    action_predictor_shift: int = 0
    # both action predictors train on samples scaled, views and key pose together, about the workspace centre by a
    # factor from 1 / (1 + this) to 1 + this (train_action_predictor's scale, RandomViewScale; 0: as collected)
    action_predictor_scale: float = 0.0
    # both action predictors train on samples stretched, views and key pose together, along x, y and z about the
    # floor under the workspace centre by factors from 1 / (1 + m) to 1 + m, m this field's entry for the axis
    # (train_action_predictor's stretch, RandomViewStretch; one number: z alone; 0: as collected)
    action_predictor_stretch: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # the action predictors read each camera's part of the task embedding area-averaged to this many cells a side
    # (ActionPredictorConfig.embedding_pool; 0: whole). On one two-instance run, 4 (which categories() uses) raised
    # ActAIM2's held-out modes from 1.17 to 1.56 and entropy from 0.13 to 0.29 at the same ssr (three trainings'
    # mean), and lowered the training objects' ssr from 0.63 to 0.60 (two)
    action_predictor_embedding_pool: int = 0
    # the models draw each way the filter saw an object's parts move as often as every other (visual_mode_weights):
    # unbalanced, a mode the samplers found twice, against ten times for the other, was never generated (a way
    # seen once counts half: two of one demo's three such ways had failed by ground truth)
    balance: bool = True
    # which records moved an object the same way, for that balance (visual_mode_weights' ways): "visual", the
    # filter's own part-and-direction groups; "embedding", groups of the task embeddings, as many per object as
    # the filter saw it move ways. Both mode selectors retrained each way on two large runs' data: ActAIM2's
    # entropy 0.82 -> 0.89 on one and 0.84 -> 0.75 on the other, the VQ-VAE's 0.86 -> 0.66 and 0.60 -> 0.31
    balance_ways: str = "visual"
    # every cluster generates one of each training object's modes (ModeSelectorLoss's coverage term): with
    # the plain ELBO (0) the clusters with no trajectory of an object generated off its modes, and failed
    mode_selector_coverage: float = 1.0
    # whose cost matches each object's embeddings to the clusters in that term (ModeSelectorLoss's
    # coverage_anchor): "scene", the object's own prior, "global", the clusters' observation-free anchors, so
    # that a cluster means the same change on every object, or "both" (the README: "One meaning per cluster")
    mode_selector_coverage_anchor: str = "scene"
    # noise on the observation features while the mode selector trains, in their std (ModeSelectorLoss's
    # obs_noise; 0: none)
    mode_selector_obs_noise: float = 0.0
    # both mode selectors' decoders (mode_selector_configs): "transformer", each its own over the flattened
    # per-view features (the CGMVAE's transformer, the VQ-VAE's MLP), or "spatial", convolutions over the pixel
    # encoder's image grid. On six4's data (only the mode selectors retrained) spatial raised ActAIM2's held-out
    # ssr 0.40 -> 0.57 and entropy 0.02 -> 0.24 (means of two seeds), and the VQ-VAE's training modes 2.17 -> 2.50;
    # it doubles the CGMVAE's training time there (100 s -> 220 s): categories() uses it, the demo keeps "transformer"
    mode_selector_decoder: str = "transformer"
    # the CGMVAE's cluster prior reads the global latent y, p(x | y, c, O), as the paper's (True), or not,
    # p(x | c, O) (False; ModeSelectorConfig's prior_latent): training fits the prior at the posterior's y, and
    # generation draws y from N(0, I)
    mode_selector_prior_latent: bool = True
    # the models train on each visual way's largest changes only (successful_records' min_share; None: every
    # success the filter passed, whose part rule lets 0.7 of a way's largest through)
    min_share: float | None = None
    # the models leave out the visual ways that only nudged their object (successful_records' min_way_share: the
    # way's largest change under this share of the object's largest; None or 0: every way). In four collections the
    # ways under 0.1 (8 trajectories) had all failed by ground truth. Both mode selectors retrained without them on
    # the six categories' data: ssr up on the training objects (ActAIM2 0.70 -> 0.76, the VQ-VAE 0.57 -> 0.78), but
    # ActAIM2's held-out modes found 1.83 -> 1.50. A whole run with 0.1 gave ActAIM2 ssr 0.72 -> 0.82 and entropy
    # 0.48 -> 0.55 on the training objects, but on the held-out ones ssr 0.58 -> 0.51 and modes found 1.67 -> 1.17,
    # behind the VQ-VAE on both (seed 0): off by default
    min_way_share: float | None = None
    # trainings of each action predictor, seeds seed, seed + 1, ...: with more than one, the pipeline keeps the one
    # whose closed-loop episodes on the training objects the visual filter passes most often
    # (select_action_predictor, selection_samples episodes per cluster). Held-out success varied from 0.26 to
    # 0.57 over five trainings of one run's predictor, and their success on the training objects ranked them
    # as it did (the README's "Choosing a training of the action predictor without labels"); categories() trains 3
    action_predictor_candidates: int = 1
    # what becomes of those trainings: "select", the visual filter's choice among them (above); "ensemble", all of
    # them read as one predictor, each output the mean of their probabilities (ActionPredictor.ensemble; no
    # choice's episodes). The README's "Reading several trainings of the action predictor as one" gives what it did
    action_predictor_combine: str = "select"
    selection_samples: int = 1
    gt_threshold: float = 0.3
    seed: int = 0
    progress: bool = True

    def __post_init__(self):
        check_encoder(self.encoder)
        if int(self.action_predictor_candidates) < 1:
            raise ValueError(f"action_predictor_candidates must be 1 or more, got {self.action_predictor_candidates}")
        if not math.isfinite(float(self.action_predictor_scale)) or float(self.action_predictor_scale) < 0:
            raise ValueError(f"action_predictor_scale must be a finite number >= 0, got {self.action_predictor_scale}")
        from .training import stretch_fractions

        self.action_predictor_stretch = stretch_fractions(self.action_predictor_stretch,
                                                          "PipelineConfig.action_predictor_stretch")
        if self.action_predictor_combine not in ACTION_PREDICTOR_COMBINES:
            raise ValueError(f"action_predictor_combine must be one of {ACTION_PREDICTOR_COMBINES}, got "
                             f"{self.action_predictor_combine!r}")
        if int(self.selection_samples) < 1:
            raise ValueError(f"selection_samples must be 1 or more, got {self.selection_samples}")

    @classmethod
    def large(cls, **overrides) -> PipelineConfig:
        """The demo's objects at the sizes that measure ActAIM2 against its baselines (about an hour on 2 cores).

        The demo collects up to 48 attempts per object, no more than one baseline's 48 closed-loop
        episodes, and ActAIM2 generates only the modes in its data: there the samplers tie with it
        on the modes found. This preset collects 64 successes per object (up to 144 attempts) and
        evaluates 6 episodes per cluster. The action predictors train 3000 steps: at the demo's 1500,
        on about three times the demo's successes, both clusters that generate storage_furniture:2's
        drawer opening failed every episode (at 3000, one of them none). The models train on the
        successes whose change is at least 0.8 of their visual way's largest (``min_share``): on one
        such collection ActAIM2 scored 0.875 ssr trained on every success the filter passed, 0.993
        trained on those (144 episodes each). ``overrides`` set any other field.
        """
        sizes = {"per_object": 64, "max_rounds": 12, "action_predictor_steps": 3000, "samples": 6, "min_share": 0.8}
        return cls(**{**sizes, **overrides})

    @classmethod
    def categories(cls, instances: int = 1, **overrides) -> PipelineConfig:
        """All six categories: ``instances`` training instances and one held-out instance of each.

        The training instances are :data:`CATEGORY_OBJECTS` (with ``instances=2``, also
        :data:`CATEGORY_OBJECTS_SECOND`; with 4, also :data:`CATEGORY_OBJECTS_MORE`), the held-out ones
        :data:`CATEGORY_HELDOUT`. 32 successes
        per object (up to 72 attempts), 2000 action-predictor steps, 3 episodes per cluster (24 per
        object and method), models trained on ``min_share`` 0.8, action predictors trained on samples
        moved by up to 2 voxels (``action_predictor_shift``; the README's "Moving the action predictors'
        samples" gives what that did on one run with two instances), both reading each camera's part of the
        task embedding as 4 x 4 cells of its pixel grid (``action_predictor_embedding_pool``; the README's
        "Pooling the task embedding for the action predictors"), both mode selectors decoding with
        convolutions over the pixel grid (``mode_selector_decoder="spatial"``; the README's "Decoding
        where the part is"). One such run with one instance took
        47 minutes: collection 6, mode selectors 2, action predictors 9, evaluation 30 (1440
        closed-loop episodes); one with two, 71 minutes (collection 14, evaluation 45: 2160 episodes).
        Both were before the spatial decoders, which on the second one's data trained the two mode
        selectors in about 7 minutes (220 s and 200 s).

        Each action predictor is trained three times (seeds ``seed`` to ``seed + 2``) and the training
        whose closed-loop episodes on the training objects the visual filter passes most often is kept
        (``action_predictor_candidates=3``, one episode per cluster; the README's "Choosing a training of
        the action predictor without labels"). Over six trainings of the conditioned predictor on one
        two-instance run's data the held-out ssr ran from 0.26 to 0.57, and the choice among seeds 0 to 2
        kept the one that was best on both splits (0.705 on the training objects against 0.52 and 0.63
        for the other two; 0.570 held out against 0.26 and 0.40). It adds two trainings of each
        predictor (about 5 minutes each at 2000 steps) and the choice's closed-loop episodes (288 per
        predictor with two instances, about 7 minutes each): about half an hour.
        ``overrides`` set any other field.
        """
        if isinstance(instances, bool) or instances not in CATEGORY_INSTANCES:
            raise ValueError(f"PipelineConfig.categories trains on {' or '.join(map(str, CATEGORY_INSTANCES))} "
                             f"instances of each category, got {instances!r}")
        objects = list(CATEGORY_OBJECTS) + (list(CATEGORY_OBJECTS_SECOND) if instances >= 2 else []) + (
            list(CATEGORY_OBJECTS_MORE) if instances == 4 else [])
        sizes = {"objects": objects, "heldout": list(CATEGORY_HELDOUT), "per_object": 32,
                 "max_rounds": 6, "action_predictor_steps": 2000, "samples": 3, "min_share": 0.8,
                 "action_predictor_shift": 2, "action_predictor_embedding_pool": 4, "mode_selector_decoder": "spatial",
                 "action_predictor_candidates": 3}
        return cls(**{**sizes, **overrides})


#: :meth:`PipelineConfig.categories`' training instances, one per category: two joints each but the faucet
#: (the demo's lever)
CATEGORY_OBJECTS = ("faucet:1", "storage_furniture:3", "table:1", "door:0", "refrigerator:1", "switch:3")
#: its held-out instances, another of each category
CATEGORY_HELDOUT = ("faucet:5", "storage_furniture:5", "table:5", "door:5", "refrigerator:5", "switch:4")
#: ``PipelineConfig.categories(instances=2)``'s second training instance of each category: its
#: lowest-numbered instance in neither tuple above (chosen by that rule, not by looking at the held-out ones)
CATEGORY_OBJECTS_SECOND = ("faucet:0", "storage_furniture:0", "table:0", "door:1", "refrigerator:0", "switch:0")
#: a second held-out instance of each category, for verdicts on twice the held-out objects (``--heldout`` or
#: ``evaluate policy --objects``): its lowest-numbered instance in none of the three tuples above (chosen by
#: that rule, not by results)
CATEGORY_HELDOUT_SECOND = ("faucet:2", "storage_furniture:1", "table:2", "door:2", "refrigerator:2", "switch:1")
#: ``PipelineConfig.categories(instances=4)``'s third and fourth training instances of each category: its two
#: lowest-numbered instances in none of the four tuples above (chosen by that rule, not by results)
CATEGORY_OBJECTS_MORE = ("faucet:3", "faucet:4", "storage_furniture:2", "storage_furniture:4", "table:3", "table:4",
                         "door:3", "door:4", "refrigerator:3", "refrigerator:4", "switch:2", "switch:5")
#: the training instances of each category :meth:`PipelineConfig.categories` takes
CATEGORY_INSTANCES = (1, 2, 4)


def _log(msg: str) -> None:
    print(f"[actaim2 pipeline] {msg}", flush=True)


def run_pipeline(out: str | Path, config: PipelineConfig | None = None) -> dict:
    """Run every stage into ``out``; returns the summary written to ``out/summary.json``."""
    from .collectors import TaskEmbedder, dataset_stats
    from .collectors.iterative import CollectionConfig, IterativeCollector, make_collection_env
    from .collectors.training_data import (
        action_predictor_data,
        check_min_share,
        check_ways,
        keypose_positions,
        mode_selector_data,
        with_generated_embeddings,
    )
    from .evaluation.closed_loop import (
        cluster_video,
        compare_methods,
        evaluate_methods,
        methods_figure,
    )
    from .evaluation.figures import heatmap_figure, tsne_figure
    from .modules.action_predictor import (
        ActionPredictorConfig,
        embedding_grid,
        fit_workspace_center,
        load_action_predictor,
        train_action_predictor,
    )
    from .modules.encoders import MultiViewEncoder, make_image_encoder
    from .modules.mode_selector import (
        evaluate_mode_selector,
        load_mode_selector,
        train_mode_selector,
    )
    from .modules.policy import check_approach_distance, check_surface, check_surface_stages
    from .modules.vqvae import (
        evaluate_vqvae_mode_selector,
        load_vqvae_mode_selector,
        train_vqvae_mode_selector,
    )
    from .objectives.gmvae import check_coverage_anchor, check_obs_noise
    from .training import TrainConfig

    cfg = config or PipelineConfig()
    check_min_share(cfg.min_share)  # before an hour of collection, not after
    check_min_share(cfg.min_way_share, "min_way_share")
    check_ways(cfg.balance_ways, "balance_ways")
    check_view_size(cfg.action_predictor_view_size)
    check_workspace(cfg.action_predictor_workspace)
    check_coverage_anchor(cfg.mode_selector_coverage_anchor)
    check_obs_noise(cfg.mode_selector_obs_noise, "mode_selector_obs_noise")
    check_mode_selector_decoder(cfg.mode_selector_decoder)
    check_surface(cfg.surface, check_surface_stages(cfg.surface_stages))
    check_approach_distance(cfg.approach_distance)
    encoder = MultiViewEncoder(make_image_encoder(check_encoder(cfg.encoder)))
    check_decoder_grid(cfg.mode_selector_decoder, getattr(encoder.image_encoder, "grid", None), encoder=cfg.encoder)
    if cfg.action_predictor_embedding_pool:  # a pool the embedding's grid cannot take, named now, not after collection
        try:
            embedding_grid(ActionPredictorConfig(embedding_dim=encoder.image_encoder.out_dim, embedding_views=1,
                                                 embedding_pool=cfg.action_predictor_embedding_pool))
        except ValueError as e:
            raise ValueError(f"action_predictor_embedding_pool: {e}") from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    t = time.perf_counter()

    # 1. collection (Algorithm 1)
    _log(f"collecting on {cfg.objects} ({cfg.per_object} successes per object, {cfg.workers} workers)")
    col = CollectionConfig(per_object=cfg.per_object, round_size=cfg.round_size, max_rounds=cfg.max_rounds,
                           workers=cfg.workers, camera_size=cfg.camera_size, num_clusters=cfg.clusters,
                           reach=cfg.reach, grasp_proposer=cfg.grasp_proposer, seed=cfg.seed,
                           gt_threshold=cfg.gt_threshold)
    collector = IterativeCollector(cfg.objects, out / "data", col, embedder=TaskEmbedder(encoder),
                                   progress=cfg.progress)
    collector.run()
    stats = dataset_stats(collector.dataset, gt_threshold=cfg.gt_threshold)
    (out / "dataset_stats.json").write_text(json.dumps(stats, indent=1))
    timings["collect_s"] = round(time.perf_counter() - t, 1)

    # 2. mode selectors: the CGMVAE and the VQ-VAE baseline
    t = time.perf_counter()
    ms_data = mode_selector_data(collector.dataset, gt_threshold=cfg.gt_threshold, balance=cfg.balance,
                                 min_share=cfg.min_share, ways=cfg.balance_ways, min_way_share=cfg.min_way_share)
    V, Do = ms_data.get(keys.OBS_FEATURES).shape[-2:]
    De = ms_data.get(keys.TASK_EMBEDDING).shape[-1]
    train_ms = TrainConfig(steps=cfg.mode_selector_steps, batch_size=64, lr=1e-3, seed=cfg.seed,
                           progress=cfg.progress, device="cpu")
    ms_path, vq_path = out / "mode_selector.pt", out / "vqvae.pt"
    ms_config, vq_config = mode_selector_configs(cfg, V, Do, De, grid=getattr(encoder.image_encoder, "grid", None))
    if not _trained(ms_path, train_ms.steps):
        _log(f"training the mode selector on {ms_data.shape[0]} successes, K={cfg.clusters}")
        train_mode_selector(ms_data, config=ms_config,
                            train=train_ms, checkpoint=ms_path, coverage_weight=cfg.mode_selector_coverage,
                            coverage_anchor=cfg.mode_selector_coverage_anchor, obs_noise=cfg.mode_selector_obs_noise)
    mode_selector = load_mode_selector(ms_path)
    if not _trained(vq_path, train_ms.steps):
        _log("training the VQ-VAE mode selector (baseline)")
        train_vqvae_mode_selector(ms_data, config=vq_config, train=train_ms, checkpoint=vq_path)
    vqvae = load_vqvae_mode_selector(vq_path)
    ms_eval = {"cgmvae": evaluate_mode_selector(mode_selector, ms_data),
               "vqvae": evaluate_vqvae_mode_selector(vqvae, ms_data)}
    gen = mode_selector.generate_all(ms_data.get(keys.OBS_FEATURES)[: max(1, 64 // cfg.clusters)]).detach()
    tsne = tsne_figure(ms_data.get(keys.TASK_EMBEDDING), gen.flatten(0, 1),
                       real_modes=ms_data.get((keys.VALIDATION, "mode")), real_clusters=mode_selector.assign(ms_data),
                       generated_clusters=torch.arange(cfg.clusters).repeat(gen.shape[0]), path=out / "tsne.png")
    timings["mode_selectors_s"] = round(time.perf_counter() - t, 1)

    # 3. action predictors: conditioned on z, and the unconditioned baseline (z = 0)
    t = time.perf_counter()
    S = cfg.action_predictor_view_size
    ap_cfg = ActionPredictorConfig(embedding_dim=V * De, embedding_views=V, dim=cfg.action_predictor_dim, view_layers=1,
                                   joint_layers=3, cond_layers=2, image_size=S, patch_size=S // 8,
                                   view_points=cfg.action_predictor_view_points,
                                   embedding_pool=cfg.action_predictor_embedding_pool)
    ap_path, ap0_path = out / "action_predictor.pt", out / "action_predictor_no_mode.pt"
    trained = next((p for p in (ap_path, candidate_path(ap_path, 0)) if p.exists()), None)
    if trained is not None:  # a resumed run renders its samples as the saved predictor was trained on
        ap_cfg = ActionPredictorConfig.from_dict(torch.load(trained, map_location="cpu", weights_only=False)["config"])
    elif cfg.action_predictor_workspace == "data":
        positions = keypose_positions(collector.dataset, min_share=cfg.min_share, min_way_share=cfg.min_way_share)
        ap_cfg.workspace_center = fit_workspace_center(positions, center=ap_cfg.workspace_center,
                                                       half_size=ap_cfg.workspace_half_size)
        _log(f"the action predictors' workspace cube: centre {ap_cfg.workspace_center}, half side "
             f"{ap_cfg.workspace_half_size} m (fitted to {positions.shape[0]} key poses)")
    ap_data = action_predictor_data(collector.dataset, ap_cfg.ortho_views(), num_points=ap_cfg.view_points,
                                    progress=cfg.progress, balance=cfg.balance,
                                    min_share=cfg.min_share, ways=cfg.balance_ways,
                                    min_way_share=cfg.min_way_share)
    train_ap = TrainConfig(steps=cfg.action_predictor_steps, batch_size=cfg.action_predictor_batch, lr=5e-4,
                           seed=cfg.seed, progress=cfg.progress, device="cpu")

    def blind():  # the unconditioned baseline's samples: z = 0 (made only when it trains)
        data = ap_data.clone()
        return data.set(keys.TASK_EMBEDDING, torch.zeros_like(data.get(keys.TASK_EMBEDDING)))

    def conditioned_samples():  # the real embeddings, and with action_predictor_generated the generated ones too
        if not cfg.action_predictor_generated:
            return ap_data
        _log("adding the mode selector's generated embeddings to the action predictor's samples")
        return with_generated_embeddings(ap_data, mode_selector, seed=cfg.seed)

    n_cand = int(cfg.action_predictor_candidates)
    selection, already = None, _selected(out) if n_cand > 1 else {}
    for conditioned, path, samples_of in ((True, ap_path, conditioned_samples), (False, ap0_path, blind)):
        data = None
        what = "the action predictor" + ("" if conditioned else " without mode conditioning (baseline)")
        targets = [path] if n_cand == 1 else [candidate_path(path, i) for i in range(n_cand)]
        for i, target in enumerate(targets):
            if not _trained(target, train_ap.steps) and path.stem not in already:  # (a choice made needs none)
                seed_i = dataclasses.replace(train_ap, seed=cfg.seed + i)
                data = samples_of() if data is None else data
                _log(f"training {what} on {data.shape[0]} key-pose samples"
                     + (f" (candidate {i + 1} of {n_cand}, seed {seed_i.seed})" if n_cand > 1 else ""))
                train_action_predictor(data, config=ap_cfg, train=seed_i, checkpoint=target,
                                       shift=cfg.action_predictor_shift, scale=cfg.action_predictor_scale,
                                       stretch=cfg.action_predictor_stretch)
    if n_cand > 1 and cfg.action_predictor_combine == "ensemble":
        selection = _ensemble_action_predictors(n_cand, (ap_path, ap0_path))
    elif n_cand > 1:
        selection = _select_action_predictors(out, cfg, n_cand, (ap_path, ap0_path))
    ap = load_action_predictor(ap_path)
    with torch.no_grad():  # one observation, one generated embedding per cluster (the paper's figure 11)
        per_cluster = mode_selector.generate_all(ap_data[:1].get(keys.OBS_FEATURES), sample=False)[0]
    heat = heatmap_figure(ap, ap_data[0].get(keys.ORTHO_VIEWS), per_cluster.flatten(1), path=out / "heatmaps.png",
                          stage=1)
    timings["action_predictors_s"] = round(time.perf_counter() - t, 1)

    # 4. closed-loop evaluation against the baselines, on training and held-out instances
    t = time.perf_counter()
    methods = build_methods(out, encoder=encoder, seed=cfg.seed, reach=cfg.reach, grasp_proposer=cfg.grasp_proposer,
                            **decoding_options(cfg))

    def env_fn(obj):
        return make_collection_env(obj, camera_size=cfg.camera_size, stepwise=True)

    results = {}
    for split, objs in (("train", cfg.objects), ("heldout", cfg.heldout)):
        if not objs:
            continue
        _log(f"closed-loop evaluation on {split} objects {objs}")
        results[split] = evaluate_methods(objs, methods, env_fn=env_fn, num_clusters=cfg.clusters,
                                          samples=cfg.samples, gt_threshold=cfg.gt_threshold, seed=cfg.seed,
                                          video_object=objs[0] if split == "train" else None, progress=cfg.progress)
        results[split]["comparison"] = compare_methods(results[split], "actaim2")
    timings["evaluate_s"] = round(time.perf_counter() - t, 1)
    frames = results["train"].pop("frames")
    video = cluster_video(frames["actaim2"], out / "clusters.gif") if frames.get("actaim2") else None
    for r in results.values():
        r.pop("frames", None)
    fig = methods_figure(results["train"], out / "methods.png")

    summary = {"objects": cfg.objects, "heldout": cfg.heldout, "config": dataclasses.asdict(cfg),
               "dataset": {"n": stats["n"], "by_sampler": stats["by_sampler"]},
               "mode_selector": ms_eval, "action_predictor_selection": selection,
               "action_predictor_workspace": {"center": list(ap.config.workspace_center),
                                              "half_size": ap.config.workspace_half_size},
               "evaluation": results,
               "timings": timings,
               "figures": {"tsne": tsne, "heatmaps": heat, "methods": fig, "video": video}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    write_report(out / "report.md", summary)
    return summary


def candidate_path(path: Path, index: int) -> Path:
    """Where the pipeline keeps training ``index`` of the predictor checkpointed at ``path``
    (``action_predictor.pt`` -> ``action_predictor.candidate0.pt``)."""
    return path.with_name(f"{path.stem}.candidate{index}{path.suffix}")


def install_action_predictor(chosen: str | Path, target: str | Path) -> Path:
    """Copy the checkpoint ``chosen`` to ``target`` (a run's ``action_predictor.pt`` or
    ``action_predictor_no_mode.pt``), atomically. A ``target`` that exists and is neither ``chosen``
    nor the same bytes is refused, not overwritten (move it away first)."""
    import os
    import shutil

    chosen, target = Path(chosen), Path(target)
    if target.exists():
        if target.resolve() == chosen.resolve() or target.read_bytes() == chosen.read_bytes():
            return target
        raise FileExistsError(f"{target} exists and is not {chosen}: move it away before installing another predictor")
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.copyfile(chosen, tmp)
    os.replace(tmp, target)
    return target


def _ensemble_action_predictors(n: int, paths: tuple[Path, Path]) -> dict:
    """Each of ``paths`` written as the ensemble of its ``n`` trainings (:meth:`ActionPredictor.ensemble`,
    ``action_predictor_combine="ensemble"``); ``{checkpoint stem: {"ensemble": n, "members": [paths]}}``.

    A resumed run keeps an ensemble of ``n`` already written; anything else at a path (a chosen training,
    an ensemble of another size) is refused, not overwritten."""
    from .modules.action_predictor import (
        ActionPredictor,
        load_action_predictor,
        save_action_predictor,
        saved_members,
    )

    done = {}
    for path in paths:
        members = [candidate_path(path, i) for i in range(n)]
        if path.exists():
            have = saved_members(torch.load(path, map_location="cpu", weights_only=False))
            if have != n:
                raise FileExistsError(f"{path} exists and is not the ensemble of {n} trainings (it has {have}): move "
                                      "it away to combine the trainings anew")
        else:
            _log(f"reading the {n} trainings of {path.stem} as one (their mean probabilities)")
            save_action_predictor(ActionPredictor.ensemble([load_action_predictor(m) for m in members]), path)
        done[path.stem] = {"ensemble": n, "members": [m.name for m in members]}
    return done


#: How :class:`PipelineConfig` combines several trainings of each action predictor (``action_predictor_combine``).
ACTION_PREDICTOR_COMBINES = ("select", "ensemble")

#: Where a pipeline run keeps its choices among trainings of the action predictors (``action_predictor_candidates``).
SELECTION_FILE = "action_predictor_selection.json"


def _selected(out: Path) -> dict:
    """The choices a pipeline run made already, ``{checkpoint stem: selection}`` (``{}`` before any)."""
    record = out / SELECTION_FILE
    return json.loads(record.read_text()) if record.exists() else {}


def _select_action_predictors(out: Path, cfg: PipelineConfig, n: int, paths: tuple[Path, Path]) -> dict:
    """The pipeline's choice among its trainings of each action predictor (:func:`select_action_predictor`),
    installed at ``paths`` and kept in ``out/action_predictor_selection.json``; a resumed run reads it back."""
    from .collectors.dataset import write_json_atomic

    saved = _selected(out)
    for conditioned, path in zip((True, False), paths, strict=True):
        name = path.stem
        if name not in saved:
            _log(f"choosing among {n} trainings of {name} by the visual filter on the training objects")
            chosen = select_action_predictor(out, [candidate_path(path, i) for i in range(n)], objects=cfg.objects,
                                             conditioned=conditioned, samples=cfg.selection_samples, seed=cfg.seed,
                                             clusters=cfg.clusters,
                                             camera_size=cfg.camera_size, **decoding_options(cfg),
                                             progress=cfg.progress)
            saved[name] = {k: v for k, v in chosen.items() if k not in ("visual", "episodes")}
            write_json_atomic(out / SELECTION_FILE, saved)
        install_action_predictor(candidate_path(path, saved[name]["chosen"]), path)  # (wherever the run is now)
    return saved


#: The methods :func:`build_methods` makes: ActAIM2, then its baselines.
METHODS = ("actaim2", "vqvae", "ap_no_mode", "random", "grasp")


#: The :class:`PipelineConfig` fields that set how the evaluated policies decode the predictor's key poses
#: (:class:`~actaim2.modules.policy.ActAIM2Policy`'s keyword arguments of the same names).
DECODING_OPTIONS = ("move_gain", "surface_stages", "surface", "approach_distance", "move_along_approach")


def decoding_options(cfg) -> dict:
    """``cfg``'s :data:`DECODING_OPTIONS`, for :func:`build_methods` and :func:`select_action_predictor`."""
    return {name: getattr(cfg, name) for name in DECODING_OPTIONS}


def _policy_decoding(move_gain, surface_stages, surface, approach_distance, move_along_approach) -> dict:
    """:class:`~actaim2.modules.policy.ActAIM2Policy`'s keyword arguments for :data:`DECODING_OPTIONS`."""
    return dict(zip(DECODING_OPTIONS, (move_gain, tuple(surface_stages), surface, approach_distance,
                                       move_along_approach), strict=True))


def build_methods(run_dir: str | Path, *, encoder=None, seed: int = 0, reach: float | None = REACH,
                  grasp_proposer: str = "antipodal", move_gain: float = 1.0,
                  surface_stages: Sequence[int] = (), surface: str = "cloud", approach_distance: float | None = None,
                  move_along_approach: bool = False) -> dict:
    """ActAIM2 and its baselines (:data:`METHODS`) from a pipeline run's checkpoints, for
    :func:`~actaim2.evaluation.closed_loop.evaluate_methods`.

    ``actaim2``: the CGMVAE mode selector plus the action predictor; ``vqvae``: the
    VQ-VAE mode selector plus the same action predictor; ``ap_no_mode``: an action
    predictor trained with no mode conditioning; ``random`` and ``grasp``: the
    collection samplers, with the collection's ``reach`` test (None: without it) and the grasp
    sampler's ``grasp_proposer`` (:func:`~actaim2.collectors.iterative.make_grasp_sampler`). The three
    policies stretch their last move by ``move_gain`` (see
    :class:`~actaim2.modules.policy.ActAIM2Policy`; 1.0: the predictors' poses as they are) and choose
    the positions of ``surface_stages`` among the points of O_init's cloud (``()``: anywhere), all of
    them or (``surface="handles"``) those of its handle-like segments; with ``approach_distance`` their
    initiation pose goes that far behind the reach they estimate, and with ``move_along_approach`` their
    last move goes along the gripper's approach axis. The policies read their observations with ``encoder``
    (default: the run's own, :func:`run_encoder`).
    """
    from .collectors.iterative import make_grasp_sampler
    from .collectors.samplers import RandomSampler
    from .modules.action_predictor import load_action_predictor
    from .modules.mode_selector import load_mode_selector
    from .modules.policy import ActAIM2Policy
    from .modules.vqvae import load_vqvae_mode_selector

    run_dir = Path(run_dir)
    need = ["mode_selector.pt", "vqvae.pt", "action_predictor.pt", "action_predictor_no_mode.pt"]
    missing = [n for n in need if not (run_dir / n).exists()]
    if missing:
        raise FileNotFoundError(f"{run_dir} lacks {missing}: run `actaim2 pipeline --out {run_dir}` first")
    encoder = encoder or run_encoder(run_dir)
    ap, ap0 = load_action_predictor(run_dir / "action_predictor.pt"), load_action_predictor(
        run_dir / "action_predictor_no_mode.pt")

    def bounds(env):
        return env.base_env.base_env.workspace_bounds(margin=0.05)

    decoding = _policy_decoding(move_gain, surface_stages, surface, approach_distance, move_along_approach)
    return {
        "actaim2": {"policy": ActAIM2Policy(ap, encoder, load_mode_selector(run_dir / "mode_selector.pt"),
                                            **decoding), "conditioned": True},
        "vqvae": {"policy": ActAIM2Policy(ap, encoder, load_vqvae_mode_selector(run_dir / "vqvae.pt"), **decoding),
                  "conditioned": True},
        "ap_no_mode": {"policy": ActAIM2Policy(ap0, encoder, None, **decoding)},
        "random": {"sampler": lambda env: RandomSampler(bounds(env), seed=seed, reach=reach)},
        "grasp": {"sampler": lambda env: make_grasp_sampler(bounds(env), grasp_proposer, seed=seed, reach=reach)},
    }


#: the image encoders a run can score and read its observations with (:func:`~actaim2.modules.encoders.make_image_encoder`)
ENCODERS = ("pixels", "vgg19", "vgg19-random")


def check_encoder(name: str) -> str:
    """``name`` if it is one of :data:`ENCODERS`, else a ValueError naming them."""
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {name!r}; choose one of {ENCODERS}")
    return name


def encoder_of_source(source: str | None) -> str:
    """The :data:`ENCODERS` name of an image encoder's ``source`` (what a dataset's ``meta.json`` keeps); None
    (a dataset from before encoders were recorded) is the pixel encoder."""
    if source is None or source.startswith("pixels"):
        return "pixels"
    if source.startswith("imagenet:"):
        return "vgg19"
    if source.startswith("random-init"):
        return "vgg19-random"
    raise ValueError(f"unknown image encoder {source!r}")


def run_encoder(run_dir: str | Path):
    """The :class:`~actaim2.modules.encoders.MultiViewEncoder` a run's models read: the one its collection scored
    with (``data/meta.json``'s ``encoder``; the pixel encoder for a run without one). A ValueError says when this
    machine cannot make it: a run scored with ImageNet VGG-19 weights where none are found locally."""
    from .modules.encoders import MultiViewEncoder, make_image_encoder

    meta = Path(run_dir) / "data" / "meta.json"
    source = json.loads(meta.read_text()).get("encoder") if meta.exists() else None
    try:
        name = encoder_of_source(source)
    except ValueError as e:
        raise ValueError(f"{meta}: {e}") from None
    encoder = MultiViewEncoder(make_image_encoder(name))
    made = getattr(encoder.image_encoder, "source", None)
    if encoder_of_source(made) != name:
        raise ValueError(f"the run was scored with {source!r} and its models read those features, but here "
                         f"{name!r} is {made!r}: put the weights where `actaim2 doctor` looks")
    return encoder


def run_summary(run_dir: str | Path) -> dict:
    """A pipeline run's ``summary.json``, or ``{}`` for a run without one (not finished, or a folder put
    together by hand); a file there that is not a JSON object is named."""
    path = Path(run_dir) / "summary.json"
    if not path.exists():
        return {}
    try:
        summary = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not a pipeline summary: not JSON ({e})") from None
    if not isinstance(summary, dict):
        raise ValueError(f"{path} is not a pipeline summary: a JSON {type(summary).__name__}, not an object")
    return summary


def run_dataset(run_dir: str | Path, encoder):
    """A pipeline run's collected dataset, checked to have been scored with ``encoder``'s image encoder (the
    episodes :func:`judge_visually` judges against its trajectories must be measured alike)."""
    from .collectors.dataset import TrajectoryDataset

    root = Path(run_dir) / "data"
    if not (root / "meta.json").exists():
        raise FileNotFoundError(f"{root} is not the run's dataset: episodes are judged against its collected "
                                "trajectories")
    dataset = TrajectoryDataset(root, create=False)
    source = getattr(encoder.image_encoder, "source", None)
    if dataset.meta.get("encoder") not in (None, source):
        raise ValueError(f"the run's trajectories were scored with {dataset.meta['encoder']!r}, and the episodes "
                         f"would be with {source!r}: their changes would not compare")
    return dataset


def judge_visually(dataset, result: dict) -> dict:
    """:func:`~actaim2.evaluation.visual.visual_metrics` of an evaluation run with ``visual=``, each object's
    episodes judged with ``dataset``'s collected trajectories of it, by the part rule's settings the
    collection used (its ``state.json``)."""
    from .evaluation.visual import visual_metrics

    reference = defaultdict(list)
    for info in dataset.infos():
        reference[info["object"]].append(info)
    state = dataset.state
    return visual_metrics(result, reference={o: reference[o] for o in result["objects"]},
                          measure=state.get("part_measure", "blend"), ratio=state.get("part_ratio"),
                          directional=state.get("part_directional", True))


#: What :func:`select_action_predictor` ranks the candidates by, in order (ties go to the next, then to the
#: earlier candidate): the visual filter's sample success rate, then the visual modes found.
SELECTION_CRITERIA = ("ssr", "modes")


def select_action_predictor(run_dir: str | Path, candidates: Sequence[str | Path], *, objects: Sequence[str] | None = None,
                            conditioned: bool = True, samples: int = 1, seed: int = 0, clusters: int | None = None,
                            camera_size: int | None = None,
                            move_gain: float = 1.0, surface_stages: Sequence[int] = (), surface: str = "cloud",
                            approach_distance: float | None = None, move_along_approach: bool = False,
                            progress: bool = True) -> dict:
    """Choose among trainings of the action predictor without labels: the one whose closed-loop episodes the
    visual success filter passes most often.

    Each candidate checkpoint drives the run's ActAIM2 policy (its CGMVAE mode selector;
    ``conditioned=False``: the unconditioned baseline, each candidate a predictor trained with no mode
    conditioning) for ``samples`` episodes per cluster on each of ``objects`` (default: the run's
    training objects, from its ``summary.json``); ``clusters`` K (default: the mode selector's; unconditioned,
    the run's, else 8) sets the episodes, ``K * samples`` per object, and every candidate draws the same
    mode-selector latents. The episodes are judged by the collection's part rule
    against the run's own collected trajectories of each object
    (:func:`~actaim2.evaluation.visual.visual_metrics`, with the rule's settings from the dataset's
    state), and the candidates are ranked by :data:`SELECTION_CRITERIA`. No ground truth is read to
    choose; each candidate's ground-truth scores of the same episodes are kept under ``validation``.

    Why this and not the fit: over five trainings of one run's predictor (seeds, schedules,
    averages), ground-truth success on the training objects ranked them as their held-out success
    did, while their fit to the collected key poses did not (the README's "Choosing a training of the
    action predictor without labels").

    Returns:
        ``{"chosen": index, "chosen_path", "criteria", "candidates": [{"path", "visual": overall,
        "validation": {"ssr", "modes_found", "normalized_entropy"}}], "objects", "visual": the
        per-object :func:`~actaim2.evaluation.visual.visual_metrics`, "episodes": {obj: {"candidate<i>": the
        object's metrics with the episodes' ``deltas`` and ``visual`` records}}}``.
    """
    from .collectors.iterative import make_collection_env
    from .collectors.success import TaskEmbedder
    from .evaluation.closed_loop import evaluate_methods
    from .evaluation.visual import EpisodeChange
    from .modules.action_predictor import load_action_predictor
    from .modules.mode_selector import load_mode_selector
    from .modules.policy import ActAIM2Policy

    run_dir = Path(run_dir)
    candidates = [Path(c) for c in candidates]
    if not candidates:
        raise ValueError("select_action_predictor needs at least one candidate checkpoint")
    missing = [str(c) for c in candidates if not c.exists()]
    if missing:
        raise FileNotFoundError(f"select_action_predictor: no checkpoint at {missing}")
    if samples < 1:
        raise ValueError(f"select_action_predictor: samples must be at least 1, got {samples}")
    saved = run_summary(run_dir)
    if objects is None:
        if "objects" not in saved:
            raise FileNotFoundError(f"select_action_predictor: {run_dir / 'summary.json'} not found: name the objects "
                                    "to score on")
        objects = saved["objects"]
    encoder = run_encoder(run_dir)
    dataset = run_dataset(run_dir, encoder)
    camera_size = int(camera_size or dataset.meta.get("camera_size") or saved.get("config", {}).get("camera_size", 128))
    mode_selector = load_mode_selector(run_dir / "mode_selector.pt") if conditioned else None
    if conditioned and clusters not in (None, mode_selector.config.num_clusters):
        raise ValueError(f"select_action_predictor: the run's mode selector has {mode_selector.config.num_clusters} "
                         f"clusters, not {clusters}")
    clusters = int(clusters or (mode_selector.config.num_clusters if conditioned
                                else saved.get("config", {}).get("clusters", 8)))
    decoding = _policy_decoding(move_gain, surface_stages, surface, approach_distance, move_along_approach)
    names = [f"candidate{i}" for i in range(len(candidates))]
    # every candidate takes ActAIM2's draws, so all of them draw the same mode-selector latents: they differ by
    # their predictor only
    methods = {name: {"policy": ActAIM2Policy(load_action_predictor(path), encoder, mode_selector, **decoding),
                      "conditioned": conditioned, "draws": "actaim2"} for name, path in zip(names, candidates, strict=True)}
    result = evaluate_methods(list(objects), methods, num_clusters=clusters, samples=samples, seed=seed,
                              visual=EpisodeChange(TaskEmbedder(encoder)), progress=progress,
                              env_fn=lambda obj: make_collection_env(obj, camera_size=camera_size, stepwise=True))
    result.pop("frames", None)
    judged = judge_visually(dataset, result)
    rows = []
    for name, path in zip(names, candidates, strict=True):
        gt = result["overall"][name]
        rows.append({"path": str(path), "visual": judged["overall"][name],
                     "validation": {k: gt[k] for k in ("ssr", "modes_found", "normalized_entropy")}})
    order = sorted(range(len(rows)), key=lambda i: tuple(-rows[i]["visual"][k] for k in SELECTION_CRITERIA) + (i,))
    return {"chosen": order[0], "chosen_path": rows[order[0]]["path"], "criteria": list(SELECTION_CRITERIA),
            "candidates": rows, "objects": list(objects), "samples": samples, "seed": seed,
            "visual": judged["objects"], "episodes": result["objects"]}


def write_report(path: Path, summary: dict) -> None:
    """The markdown report of a pipeline run."""
    from .evaluation.closed_loop import markdown_tables

    ds = summary["dataset"]
    lines = ["# ActAIM2 pipeline report", "",
             f"Objects: {', '.join(summary['objects'])}; held out: {', '.join(summary['heldout']) or 'none'}.", "",
             "## Data collection", "", "| sampler | attempts | filter pass rate | gt success rate | gt modes |",
             "|---|---|---|---|---|"]
    for s, v in ds["by_sampler"].items():
        lines.append(f"| {s} | {v['attempts']} | {v['filter_pass_rate']} | {v['gt_success_rate']} | "
                     f"{v['gt_modes_found']} |")
    reach = summary.get("config", {}).get("reach")
    lines += ["", "The random and grasp samplers, in collection and as baselines, "
              + (f"keep their key poses within {reach} m of the arm's shoulder." if reach else "have no reach test.")
              + f" The grasp sampler's proposer: {summary.get('config', {}).get('grasp_proposer', 'antipodal')}."]
    ms = summary["mode_selector"]
    lines += ["", "## Mode selector", "", "```", json.dumps(ms, indent=1), "```", "",
              f"![t-SNE of real and generated task embeddings]({Path(summary['figures']['tsne']).name})", "",
              "## Action predictor", ""]
    cfg = summary.get("config", {})
    ws = summary.get("action_predictor_workspace")
    if ws:  # runs from before it was recorded had the default cube
        how = ("fitted to the training data's key poses" if cfg.get("action_predictor_workspace") == "data"
               else "the default")
        lines += [f"Workspace cube of the views and heatmaps: centre {ws['center']}, half side {ws['half_size']} m "
                  f"({how}).", ""]
    if cfg.get("action_predictor_generated"):
        lines += ["The conditioned action predictor trained on the real task embeddings and, on a copy of its "
                  "samples, on the mode selector's generations for each sample's cluster.", ""]
    lines += [f"![heatmaps]({Path(summary['figures']['heatmaps']).name})", "", "## Closed-loop evaluation", ""]
    if cfg.get("clusters"):
        k, n = cfg["clusters"], cfg.get("samples", 1)
        lines += [f"ActAIM2 and the VQ-VAE variant run {n} episode{'s' if n != 1 else ''} for each of their "
                  f"K = {k} clusters on every object; the other methods run as many ({k * n}) in all. The ssr "
                  "interval is the 95 % Wilson interval of the pooled episodes.", ""]
    if cfg.get("move_gain", 1.0) != 1.0:  # runs from before the option executed the predictors' poses as they were
        lines += [f"The three policies stretched their last key pose's move from the grasp by {cfg['move_gain']} "
                  "(move_gain).", ""]
    if cfg.get("surface_stages"):
        among = "the points of the handle-like segments of O_init's fused cloud (all of its points where it had " \
                "none)" if cfg.get("surface") == "handles" else "the points of O_init's fused cloud"
        lines += ["The three policies chose the positions of stages "
                  f"{', '.join(str(s) for s in cfg['surface_stages'])} among {among}, the "
                  "best by the action predictor's heatmaps (surface_stages, surface).", ""]
    if cfg.get("approach_distance"):
        lines += [f"The three policies placed their initiation pose {cfg['approach_distance']} m behind the reaching "
                  "pose they estimated from O_init, along its approach axis, as the samplers place theirs "
                  "(approach_distance).", ""]
    if cfg.get("move_along_approach"):
        lines += ["The three policies made their last move along the gripper's approach axis, its whole length "
                  "(move_along_approach).", ""]
    for name, sel in (summary.get("action_predictor_selection") or {}).items():
        if sel.get("ensemble"):
            lines += [f"{name}: its {sel['ensemble']} trainings read as one, each output the mean of their "
                      "probabilities (action_predictor_combine='ensemble').", ""]
            continue
        ranked = ", ".join(f"{c['visual']['ssr']:.3f}" for c in sel["candidates"])
        lines += [f"{name}: of {len(sel['candidates'])} trainings, the one whose episodes on the training objects the "
                  f"visual filter passed most often (candidate {sel['chosen']}; visual ssr {ranked}).", ""]
    if cfg.get("balance"):
        grouped = ("grouped by their task embeddings, as many groups per object as the filter saw it move ways"
                   if cfg.get("balance_ways") == "embedding" else "as the success filter saw its parts move")
        lines += ["The mode selectors and the action predictors drew each way an object moved as often as every "
                  f"other (no ground truth), however often the samplers found it: the ways {grouped}.", ""]
    if cfg.get("min_way_share"):
        lines += [f"The models left out the visual ways whose largest change was under {cfg['min_way_share']} of "
                  "their object's largest (min_way_share): ways that only nudged the object.", ""]
    if cfg.get("mode_selector_coverage"):
        how = {"global": " by the clusters' observation-free anchors, shared by every object",
               "both": " by each object's own prior and the clusters' observation-free anchors together"
               }.get(cfg.get("mode_selector_coverage_anchor"), "")
        lines += ["While the mode selector trained, its clusters were matched to each training object's "
                  f"embeddings (its coverage term){how}, so that every cluster generates one of the object's modes.",
                  ""]
    if cfg.get("mode_selector_decoder") == "spatial":
        lines += ["Both mode selectors decoded their embeddings with convolutions over each view's pixel grid "
                  "(mode_selector_decoder='spatial').", ""]
    if cfg.get("mode_selector_prior_latent") is False:
        lines += ["The mode selector's cluster prior did not read the global latent y: p(x | c, O) "
                  "(mode_selector_prior_latent=False).", ""]
    if cfg.get("mode_selector_obs_noise"):
        lines += [f"The mode selector trained on observation features with noise of {cfg['mode_selector_obs_noise']} "
                  "of their std added (obs_noise).", ""]
    for split, res in summary["evaluation"].items():
        lines += [f"### {split} instances", "", markdown_tables(res)]
    lines += [f"![methods]({Path(summary['figures']['methods']).name})", "",
              "The last panel is each method's discovery curve on the training objects: the modes found in b "
              "episodes per object, expected over every choice of b of its episodes (means over objects). Given "
              "enough episodes, a sampler finds every mode it can reach; the curve shows how many episodes that "
              "takes.", ""]
    if summary["figures"].get("video"):
        lines += ["Each cluster's execution on the first object (one frame per key pose):", "",
                  f"![clusters]({Path(summary['figures']['video']).name})", ""]
    lines += ["## Timings (s)", "", "```", json.dumps(summary["timings"]), "```", ""]
    path.write_text("\n".join(lines))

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
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from . import keys
from .robot import REACH


def check_decoder_grid(decoder: str, grid: tuple[int, int, int] | None, *, encoder: str | None = None) -> None:
    """A ValueError where ``decoder`` (:attr:`PipelineConfig.mode_selector_decoder`) is not a ModeSelectorConfig
    decoder, or is ``"spatial"`` and would read features that are not an image grid (``grid`` None: not the
    pixel encoder's; ``encoder``: its name, for the message)."""
    from .modules.mode_selector import DECODERS

    if decoder not in DECODERS:
        raise ValueError(f"mode_selector_decoder {decoder!r}: choose one of {DECODERS}")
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
    """
    from .modules.mode_selector import ModeSelectorConfig
    from .modules.vqvae import VQVAEConfig

    check_decoder_grid(cfg.mode_selector_decoder, grid)
    spatial = cfg.mode_selector_decoder == "spatial"
    sizes = dict(num_views=views, obs_dim=obs_dim, embedding_dim=embedding_dim, num_clusters=cfg.clusters,
                 spatial_grid=grid if spatial else None)
    return (ModeSelectorConfig(**sizes, decoder="spatial" if spatial else "transformer"),
            VQVAEConfig(**sizes, decoder="spatial" if spatial else "mlp"))


def _trained(path: Path, steps: int) -> bool:
    """Whether the checkpoint at ``path`` has trained ``steps`` steps; one cut off before resumes from where it is."""
    from .trainers import checkpoint_step

    return checkpoint_step(path) >= steps


@dataclass
class PipelineConfig:
    """What a pipeline run collects, trains and evaluates (defaults: the CPU demo, about 16 minutes on 2 cores).

    Collection (:class:`~actaim2.collectors.iterative.CollectionConfig`): ``objects`` (training objects, object
    specs), ``heldout`` (evaluated only), ``per_object`` successes wanted per object in rounds of ``round_size``
    attempts, at most ``max_rounds`` rounds, on ``workers`` processes, five cameras of ``camera_size`` pixels a
    side; the random and grasp samplers keep their key poses within ``reach`` metres of the arm's shoulder (None:
    no reach test) and the grasp sampler proposes grasps with ``grasp_proposer``. ``encoder`` (:data:`ENCODERS`)
    is the frozen image encoder of the task embeddings and of the models' observation features; ``gt_threshold``
    the share of a joint's range that counts as success for validation (ground truth is never read to train).

    Models: ``clusters`` K of the CGMVAE, the VQ-VAE and the collection's GMM; both mode selectors train
    ``mode_selector_steps`` steps with ``mode_selector_decoder`` (``"transformer"`` or ``"spatial"``); both action
    predictors ``action_predictor_steps`` steps in minibatches of ``action_predictor_batch``, width
    ``action_predictor_dim``, over orthographic views of ``action_predictor_view_size`` pixels a side rendered from
    ``action_predictor_view_points`` points, on samples moved by up to ``action_predictor_shift`` voxels
    (:class:`~actaim2.envs.transforms.RandomViewShift`), reading the task embedding pooled to
    ``action_predictor_embedding_pool`` cells a side (0: whole). The models train on the successes whose change is
    at least ``min_share`` of their visual way's largest (None: every success), each way an object moved drawn as
    often as every other. With ``action_predictor_candidates`` > 1 each action predictor is trained that many times
    (seeds ``seed``, ``seed + 1``, ...) and the training whose closed-loop episodes on the training objects the
    visual filter passes most often is kept (:func:`select_action_predictor`).

    Evaluation: ``samples`` closed-loop episodes per cluster (K * samples per object and method), seeded by
    ``seed``. Defaults chosen in docs/experiments/README.md.
    """

    objects: list = field(default_factory=lambda: ["storage_furniture:2", "storage_furniture:3", "faucet:1"])
    heldout: list = field(default_factory=lambda: ["storage_furniture:5", "faucet:5"])
    per_object: int = 24  # (why: docs/experiments/collection.md)
    round_size: int = 12
    max_rounds: int = 4
    workers: int = 2
    camera_size: int = 128
    clusters: int = 8  # the paper's K
    reach: float | None = REACH
    grasp_proposer: str = "antipodal"
    samples: int = 1
    encoder: str = "pixels"  # (why: docs/experiments/encoders.md)
    mode_selector_steps: int = 1200  # (why: docs/experiments/mode-selector.md)
    action_predictor_steps: int = 1500  # (why: docs/experiments/action-predictor.md)
    action_predictor_batch: int = 8
    action_predictor_dim: int = 96
    action_predictor_view_size: int = 64
    action_predictor_view_points: int = 8192
    action_predictor_shift: int = 0  # (why: docs/experiments/view-augmentation.md)
    action_predictor_embedding_pool: int = 0  # (why: docs/experiments/action-predictor.md)
    mode_selector_decoder: str = "transformer"  # (why: docs/experiments/mode-selector.md)
    min_share: float | None = None  # (why: docs/experiments/training-data.md)
    action_predictor_candidates: int = 1  # (why: docs/experiments/action-predictor.md)
    gt_threshold: float = 0.3
    seed: int = 0

    def __post_init__(self):
        check_encoder(self.encoder)
        for name in _POSITIVE_FIELDS + _NON_NEGATIVE_FIELDS:
            value, least = getattr(self, name), 0 if name in _NON_NEGATIVE_FIELDS else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be a whole number, {least} or more, got {value!r}")
        if self.action_predictor_view_size % 8:  # each view is cut into 8 x 8 patches
            raise ValueError("action_predictor_view_size must be a positive multiple of 8 (pixels), got "
                             f"{self.action_predictor_view_size!r}")

    @classmethod
    def large(cls, **overrides) -> PipelineConfig:
        """The demo's objects at the sizes below (about an hour on 2 cores); ``overrides`` set any other field.
        Sizes chosen in docs/experiments/presets.md."""
        sizes = {"per_object": 64, "max_rounds": 12, "action_predictor_steps": 3000, "samples": 6, "min_share": 0.8}
        return cls(**{**sizes, **overrides})

    @classmethod
    def categories(cls, instances: int = 1, **overrides) -> PipelineConfig:
        """All six categories: ``instances`` (1 or 2) training instances of each (:data:`CATEGORY_OBJECTS`, then
        :data:`CATEGORY_OBJECTS_SECOND`) and one held out (:data:`CATEGORY_HELDOUT`), at the sizes below (on 2 cores
        about 75 minutes with one instance, 100 with two). ``overrides`` set any other field.
        Sizes chosen in docs/experiments/presets.md."""
        if isinstance(instances, bool) or instances not in CATEGORY_INSTANCES:
            raise ValueError(f"PipelineConfig.categories trains on {' or '.join(map(str, CATEGORY_INSTANCES))} "
                             f"instances of each category, got {instances!r}")
        objects = list(CATEGORY_OBJECTS) + (list(CATEGORY_OBJECTS_SECOND) if instances >= 2 else [])
        sizes = {"objects": objects, "heldout": list(CATEGORY_HELDOUT), "per_object": 32,
                 "max_rounds": 6, "action_predictor_steps": 2000, "samples": 3, "min_share": 0.8,
                 "action_predictor_shift": 2, "action_predictor_embedding_pool": 4, "mode_selector_decoder": "spatial",
                 "action_predictor_candidates": 3}
        return cls(**{**sizes, **overrides})


#: The :class:`PipelineConfig` fields that are whole numbers, 1 or more
_POSITIVE_FIELDS = ("per_object", "round_size", "max_rounds", "workers", "camera_size", "clusters", "samples",
                    "mode_selector_steps", "action_predictor_steps", "action_predictor_batch", "action_predictor_dim",
                    "action_predictor_view_size", "action_predictor_view_points", "action_predictor_candidates")
#: and those that are whole numbers, 0 or more
_NON_NEGATIVE_FIELDS = ("action_predictor_shift", "action_predictor_embedding_pool")

#: :meth:`PipelineConfig.categories`' training instances, one per category: two joints each but the faucet
#: (the demo's lever)
CATEGORY_OBJECTS = ("faucet:1", "storage_furniture:3", "table:1", "door:0", "refrigerator:1", "switch:3")
#: its held-out instances, another of each category
CATEGORY_HELDOUT = ("faucet:5", "storage_furniture:5", "table:5", "door:5", "refrigerator:5", "switch:4")
#: ``PipelineConfig.categories(instances=2)``'s second training instance of each category: its
#: lowest-numbered instance in neither tuple above (chosen by that rule, not by looking at the held-out ones)
CATEGORY_OBJECTS_SECOND = ("faucet:0", "storage_furniture:0", "table:0", "door:1", "refrigerator:0", "switch:0")
#: the training instances of each category :meth:`PipelineConfig.categories` takes
CATEGORY_INSTANCES = (1, 2)


def _log(msg: str) -> None:
    print(f"[actaim2 pipeline] {msg}", flush=True)


def run_pipeline(out: str | Path, config: PipelineConfig | None = None, *, progress: bool = True) -> dict:
    """Run every stage into ``out`` (``progress``: progress bars); returns the summary written to
    ``out/summary.json``."""
    from .collectors import TaskEmbedder, dataset_stats
    from .collectors.iterative import CollectionConfig, IterativeCollector, make_collection_env
    from .collectors.training_data import action_predictor_data, check_min_share, mode_selector_data
    from .evaluation.closed_loop import (
        cluster_video,
        compare_methods,
        evaluate_methods,
        methods_figure,
    )
    from .evaluation.figures import heatmap_figure, tsne_figure
    from .modules.action_predictor import ActionPredictorConfig, embedding_grid
    from .modules.encoders import MultiViewEncoder, make_image_encoder
    from .trainers import (
        TrainConfig,
        evaluate_mode_selector,
        evaluate_vqvae_mode_selector,
        load_action_predictor,
        load_mode_selector,
        load_vqvae_mode_selector,
        train_action_predictor,
        train_mode_selector,
        train_vqvae_mode_selector,
    )

    cfg = config or PipelineConfig()
    cfg.__post_init__()  # again: a field may have been set after construction
    check_min_share(cfg.min_share)  # before an hour of collection, not after
    encoder = MultiViewEncoder(make_image_encoder(cfg.encoder))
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
                           reach=cfg.reach, grasp_proposer=cfg.grasp_proposer, seed=cfg.seed)
    collector = IterativeCollector(cfg.objects, out / "data", col, embedder=TaskEmbedder(encoder),
                                   progress=progress)
    collector.run()
    stats = dataset_stats(collector.dataset, gt_threshold=cfg.gt_threshold)
    (out / "dataset_stats.json").write_text(json.dumps(stats, indent=1))
    timings["collect_s"] = round(time.perf_counter() - t, 1)

    # 2. mode selectors: the CGMVAE and the VQ-VAE baseline
    t = time.perf_counter()
    ms_data = mode_selector_data(collector.dataset, gt_threshold=cfg.gt_threshold, min_share=cfg.min_share)
    V, Do = ms_data.get(keys.OBS_FEATURES).shape[-2:]
    De = ms_data.get(keys.TASK_EMBEDDING).shape[-1]
    train_ms = TrainConfig(steps=cfg.mode_selector_steps, batch_size=64, lr=1e-3, seed=cfg.seed,
                           progress=progress, device="cpu")
    ms_path, vq_path = out / "mode_selector.pt", out / "vqvae.pt"
    ms_config, vq_config = mode_selector_configs(cfg, V, Do, De, grid=getattr(encoder.image_encoder, "grid", None))
    if not _trained(ms_path, train_ms.steps):
        _log(f"training the mode selector on {ms_data.shape[0]} successes, K={cfg.clusters}")
        train_mode_selector(ms_data, config=ms_config, train=train_ms, checkpoint=ms_path)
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
    ap_data = action_predictor_data(collector.dataset, ap_cfg.ortho_views(), num_points=ap_cfg.view_points,
                                    progress=progress, min_share=cfg.min_share)
    train_ap = TrainConfig(steps=cfg.action_predictor_steps, batch_size=cfg.action_predictor_batch, lr=5e-4,
                           seed=cfg.seed, progress=progress, device="cpu")

    def blind():  # the unconditioned baseline's samples: z = 0 (made only when it trains)
        data = ap_data.clone()
        return data.set(keys.TASK_EMBEDDING, torch.zeros_like(data.get(keys.TASK_EMBEDDING)))

    n_cand = int(cfg.action_predictor_candidates)
    already = _selected(out) if n_cand > 1 else {}
    for conditioned, path, samples_of in ((True, ap_path, lambda: ap_data), (False, ap0_path, blind)):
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
                                       shift=cfg.action_predictor_shift)
    selection = _select_action_predictors(out, cfg, n_cand, (ap_path, ap0_path), progress) if n_cand > 1 else None
    ap = load_action_predictor(ap_path)
    with torch.no_grad():  # one observation, one generated embedding per cluster (the paper's figure 11)
        per_cluster = mode_selector.generate_all(ap_data[:1].get(keys.OBS_FEATURES), sample=False)[0]
    heat = heatmap_figure(ap, ap_data[0].get(keys.ORTHO_VIEWS), per_cluster.flatten(1), path=out / "heatmaps.png",
                          stage=1)
    timings["action_predictors_s"] = round(time.perf_counter() - t, 1)

    # 4. closed-loop evaluation against the baselines, on training and held-out instances
    t = time.perf_counter()
    methods = build_methods(out, encoder=encoder, seed=cfg.seed, reach=cfg.reach, grasp_proposer=cfg.grasp_proposer)

    def env_fn(obj):
        return make_collection_env(obj, camera_size=cfg.camera_size, stepwise=True)

    results = {}
    for split, objs in (("train", cfg.objects), ("heldout", cfg.heldout)):
        if not objs:
            continue
        _log(f"closed-loop evaluation on {split} objects {objs}")
        results[split] = evaluate_methods(objs, methods, env_fn=env_fn, num_clusters=cfg.clusters,
                                          samples=cfg.samples, gt_threshold=cfg.gt_threshold, seed=cfg.seed,
                                          video_object=objs[0] if split == "train" else None, progress=progress)
        results[split]["comparison"] = compare_methods(results[split], "actaim2")
    timings["evaluate_s"] = round(time.perf_counter() - t, 1)
    frames = results["train"].pop("frames")
    video = cluster_video(frames["actaim2"], out / "clusters.gif") if frames.get("actaim2") else None
    for r in results.values():
        r.pop("frames", None)
    fig = methods_figure(results["train"], out / "methods.png")

    summary = {"objects": cfg.objects, "heldout": cfg.heldout, "config": dataclasses.asdict(cfg),
               "dataset": {"n": stats["n"], "by_sampler": stats["by_sampler"]},
               "mode_selector": ms_eval, "action_predictor_selection": selection, "evaluation": results,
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


#: Where a pipeline run keeps its choices among trainings of the action predictors (``action_predictor_candidates``).
SELECTION_FILE = "action_predictor_selection.json"


def _selected(out: Path) -> dict:
    """The choices a pipeline run made already, ``{checkpoint stem: selection}`` (``{}`` before any)."""
    record = out / SELECTION_FILE
    return json.loads(record.read_text()) if record.exists() else {}


def _select_action_predictors(out: Path, cfg: PipelineConfig, n: int, paths: tuple[Path, Path],
                              progress: bool = True) -> dict:
    """The pipeline's choice among its trainings of each action predictor (:func:`select_action_predictor`),
    installed at ``paths`` and kept in ``out/action_predictor_selection.json``; a resumed run reads it back."""
    from .collectors.dataset import write_json_atomic

    saved = _selected(out)
    for conditioned, path in zip((True, False), paths, strict=True):
        name = path.stem
        if name not in saved:
            _log(f"choosing among {n} trainings of {name} by the visual filter on the training objects")
            chosen = select_action_predictor(out, [candidate_path(path, i) for i in range(n)], objects=cfg.objects,
                                             conditioned=conditioned, seed=cfg.seed, clusters=cfg.clusters,
                                             camera_size=cfg.camera_size, progress=progress)
            saved[name] = {k: v for k, v in chosen.items() if k not in ("visual", "episodes")}
            write_json_atomic(out / SELECTION_FILE, saved)
        install_action_predictor(candidate_path(path, saved[name]["chosen"]), path)  # (wherever the run is now)
    return saved


#: The methods :func:`build_methods` makes: ActAIM2, then its baselines.
METHODS = ("actaim2", "vqvae", "ap_no_mode", "random", "grasp")


def build_methods(run_dir: str | Path, *, encoder=None, seed: int = 0, reach: float | None = REACH,
                  grasp_proposer: str = "antipodal") -> dict:
    """ActAIM2 and its baselines (:data:`METHODS`) from a pipeline run's checkpoints, for
    :func:`~actaim2.evaluation.closed_loop.evaluate_methods`.

    ``actaim2``: the CGMVAE mode selector plus the action predictor; ``vqvae``: the
    VQ-VAE mode selector plus the same action predictor; ``ap_no_mode``: an action
    predictor trained with no mode conditioning; ``random`` and ``grasp``: the
    collection samplers, with the collection's ``reach`` test (None: without it) and the grasp
    sampler's ``grasp_proposer`` (:func:`~actaim2.collectors.iterative.make_grasp_sampler`). The policies
    read their observations with ``encoder`` (default: the run's own, :func:`run_encoder`).
    """
    from .collectors.iterative import make_grasp_sampler
    from .collectors.samplers import RandomSampler
    from .modules.policy import ActAIM2Policy
    from .trainers import load_action_predictor, load_mode_selector, load_vqvae_mode_selector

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

    return {
        "actaim2": {"policy": ActAIM2Policy(ap, encoder, load_mode_selector(run_dir / "mode_selector.pt")),
                    "conditioned": True},
        "vqvae": {"policy": ActAIM2Policy(ap, encoder, load_vqvae_mode_selector(run_dir / "vqvae.pt")),
                  "conditioned": True},
        "ap_no_mode": {"policy": ActAIM2Policy(ap0, encoder, None)},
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
    episodes judged with ``dataset``'s collected trajectories of it, by the part rule's ratio the
    collection used (its ``state.json``)."""
    from .evaluation.visual import visual_metrics

    reference = defaultdict(list)
    for info in dataset.infos():
        reference[info["object"]].append(info)
    return visual_metrics(result, reference={o: reference[o] for o in result["objects"]},
                          ratio=dataset.state.get("part_ratio"))


#: What :func:`select_action_predictor` ranks the candidates by, in order (ties go to the next, then to the
#: earlier candidate): the visual filter's sample success rate, then the visual modes found.
SELECTION_CRITERIA = ("ssr", "modes")


def select_action_predictor(run_dir: str | Path, candidates: Sequence[str | Path], *, objects: Sequence[str] | None = None,
                            conditioned: bool = True, samples: int = 1, seed: int = 0, clusters: int | None = None,
                            camera_size: int | None = None, progress: bool = True) -> dict:
    """Choose among trainings of the action predictor without labels: the one whose closed-loop episodes the
    visual success filter passes most often.

    Each candidate checkpoint drives the run's ActAIM2 policy (its CGMVAE mode selector;
    ``conditioned=False``: the unconditioned baseline) for ``samples`` episodes per cluster on each of
    ``objects`` (default: the run's training objects, from its ``summary.json``); ``clusters`` K (default:
    the mode selector's; unconditioned, the run's, else 8), every candidate drawing the same latents. The
    episodes are judged against the run's collected trajectories of each object
    (:func:`~actaim2.evaluation.visual.visual_metrics`) and the candidates ranked by
    :data:`SELECTION_CRITERIA`; each one's ground-truth scores are kept under ``validation`` only.
    Chosen so in docs/experiments/action-predictor.md.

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
    from .modules.policy import ActAIM2Policy
    from .trainers import load_action_predictor, load_mode_selector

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
    names = [f"candidate{i}" for i in range(len(candidates))]
    # every candidate takes ActAIM2's draws, so all of them draw the same mode-selector latents: they differ by
    # their predictor only
    methods = {name: {"policy": ActAIM2Policy(load_action_predictor(path), encoder, mode_selector),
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

    ds, cfg, figures = summary["dataset"], summary["config"], summary["figures"]
    lines = ["# ActAIM2 pipeline report", "",
             f"Objects: {', '.join(summary['objects'])}; held out: {', '.join(summary['heldout']) or 'none'}.", "",
             "## Data collection", "", "| sampler | attempts | filter pass rate | gt success rate | gt modes |",
             "|---|---|---|---|---|"]
    for s, v in ds["by_sampler"].items():
        lines.append(f"| {s} | {v['attempts']} | {v['filter_pass_rate']} | {v['gt_success_rate']} | "
                     f"{v['gt_modes_found']} |")
    reach, k, n = cfg["reach"], cfg["clusters"], cfg["samples"]
    lines += ["", "The random and grasp samplers, in collection and as baselines, "
              + (f"keep their key poses within {reach} m of the arm's shoulder." if reach else "have no reach test.")
              + f" The grasp sampler's proposer: {cfg['grasp_proposer']}.",
              "", "## Mode selector", "", "```", json.dumps(summary["mode_selector"], indent=1), "```", "",
              f"![t-SNE of real and generated task embeddings]({Path(figures['tsne']).name})", "",
              "## Action predictor", "", f"![heatmaps]({Path(figures['heatmaps']).name})", "",
              "## Closed-loop evaluation", "",
              f"ActAIM2 and the VQ-VAE variant run {n} episode{'s' if n != 1 else ''} for each of their "
              f"K = {k} clusters on every object; the other methods run as many ({k * n}) in all. The ssr "
              "interval is the 95 % Wilson interval of the pooled episodes.", ""]
    for name, sel in (summary.get("action_predictor_selection") or {}).items():
        ranked = ", ".join(f"{c['visual']['ssr']:.3f}" for c in sel["candidates"])
        lines += [f"{name}: of {len(sel['candidates'])} trainings, the one whose episodes on the training objects the "
                  f"visual filter passed most often (candidate {sel['chosen']}; visual ssr {ranked}).", ""]
    lines += ["The mode selectors and the action predictors drew each way an object moved as often as every "
              "other (no ground truth), however often the samplers found it: the ways as the success filter saw "
              "its parts move. While the mode selector trained, its clusters were matched to each training "
              "object's embeddings (its coverage term), so that every cluster generates one of the object's "
              "modes.", ""]
    if cfg["mode_selector_decoder"] == "spatial":
        lines += ["Both mode selectors decoded their embeddings with convolutions over each view's pixel grid "
                  "(mode_selector_decoder='spatial').", ""]
    for split, res in summary["evaluation"].items():
        lines += [f"### {split} instances", "", markdown_tables(res)]
    lines += [f"![methods]({Path(figures['methods']).name})", "",
              "The last panel is each method's discovery curve on the training objects: the modes found in b "
              "episodes per object, expected over every choice of b of its episodes (means over objects). Given "
              "enough episodes, a sampler finds every mode it can reach; the curve shows how many episodes that "
              "takes.", ""]
    if figures["video"]:
        lines += ["Each cluster's execution on the first object (one frame per key pose):", "",
                  f"![clusters]({Path(figures['video']).name})", ""]
    lines += ["## Timings (s)", "", "```", json.dumps(summary["timings"]), "```", ""]
    path.write_text("\n".join(lines))

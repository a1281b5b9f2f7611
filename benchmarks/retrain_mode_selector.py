"""Retrain only one of a pipeline run's mode selectors, with another decoder, coverage anchor, noise, seed or length.

Copies the run's other checkpoints (the other mode selector and both action predictors) into ``--out``,
links its ``data/``, and trains ``mode_selector.pt`` (``--model cgmvae``) or ``vqvae.pt`` (``--model
vqvae``) there on the data the pipeline trained it on (the run's ``summary.json`` config: balance, ways,
min_share, min_way_share, clusters, steps; ``--steps`` and ``--batch-size`` change the last and the batch of
64), so that ``actaim2 evaluate policy --run OUT --methods actaim2``
(or ``vqvae``) ``--objects ...`` measures that mode selector alone. Prints JSON: the options and the
model's report (``evaluate_mode_selector``'s, or the pipeline's for the VQ-VAE; ``direction_agreement`` in both).

    .venv/bin/python benchmarks/retrain_mode_selector.py --run outputs/six4 --out outputs/six4_sp1 \\
        --decoder spatial --seed 1
    .venv/bin/python benchmarks/retrain_mode_selector.py --run outputs/six4 --out outputs/six4_vqsp \\
        --model vqvae --decoder spatial --seed 0

The CGMVAE-only options (coverage anchor, weight and noise, the prior's observation and latent) are refused with
``--model vqvae``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

NEED = ("data", "summary.json", "mode_selector.pt", "vqvae.pt", "action_predictor.pt", "action_predictor_no_mode.pt")
#: each model's checkpoint in a run
CHECKPOINT = {"cgmvae": "mode_selector.pt", "vqvae": "vqvae.pt"}


def main(argv=None) -> dict:
    from actaim2.objectives.gmvae import COVERAGE_ANCHORS, check_obs_noise

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a finished pipeline output folder")
    p.add_argument("--out", required=True, help="the new run folder (the retrained model's checkpoint is resumed if there)")
    p.add_argument("--model", choices=tuple(CHECKPOINT), default="cgmvae", help="which mode selector to retrain")
    p.add_argument("--coverage-anchor", choices=COVERAGE_ANCHORS, default=None, help="(cgmvae) default scene")
    p.add_argument("--obs-noise", type=float, default=None, help="(cgmvae) default 0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--decoder", choices=("flat", "spatial"), default="flat",
                   help="flat: the model's own decoder over the flattened features (the CGMVAE's transformer, the "
                        "VQ-VAE's MLP); spatial: convolutions over the pixel features' grid (the pipeline's encoder)")
    p.add_argument("--coverage-weight", type=float, default=None,
                   help="(cgmvae) the coverage term's weight (default: the run's mode_selector_coverage)")
    p.add_argument("--no-prior-observation", action="store_true",
                   help="(cgmvae) the cluster prior p(x | y, c) does not read the observation")
    p.add_argument("--no-prior-latent", action="store_true",
                   help="(cgmvae) the cluster prior p(x | c, O) does not read the global latent y")
    p.add_argument("--steps", type=int, default=None,
                   help="training steps, the warm-up's share included (default: the run's mode_selector_steps)")
    p.add_argument("--batch-size", type=int, default=64, help="samples per step (default 64, the pipeline's)")
    p.add_argument("--json", action="store_true", help="only the JSON, on one line")
    args = p.parse_args(argv)
    if (args.steps is not None and args.steps < 1) or args.batch_size < 1:
        p.error(f"--steps and --batch-size must be 1 or more, got {args.steps} and {args.batch_size}")
    run, out = Path(args.run), Path(args.out)
    only = {"--coverage-anchor": args.coverage_anchor is not None, "--obs-noise": args.obs_noise is not None,
            "--coverage-weight": args.coverage_weight is not None, "--no-prior-observation": args.no_prior_observation,
            "--no-prior-latent": args.no_prior_latent}
    if args.model == "vqvae" and any(only.values()):
        p.error(f"{[k for k, v in only.items() if v]} are the CGMVAE's options, not the VQ-VAE's")
    if args.no_prior_observation and args.no_prior_latent:
        p.error("--no-prior-observation with --no-prior-latent leaves the cluster prior no input")
    missing = [str(run / n) for n in NEED if not (run / n).exists()]
    if missing:
        p.error(f"--run {run}: not a finished pipeline run, missing {missing}")
    if out.resolve() == run.resolve():
        p.error("--out must be another folder than --run (its mode selector would be overwritten)")
    anchor = args.coverage_anchor or "scene"
    obs_noise = 0.0 if args.obs_noise is None else args.obs_noise
    try:
        check_obs_noise(obs_noise, "--obs-noise")
    except ValueError as e:
        p.error(str(e))

    from actaim2 import keys
    from actaim2.collectors.dataset import TrajectoryDataset
    from actaim2.collectors.training_data import mode_selector_data
    from actaim2.modules.encoders import pixel_grid
    from actaim2.modules.mode_selector import (
        ModeSelectorConfig,
        evaluate_mode_selector,
        train_mode_selector,
    )
    from actaim2.modules.vqvae import (
        VQVAEConfig,
        evaluate_vqvae_mode_selector,
        train_vqvae_mode_selector,
    )
    from actaim2.training import TrainConfig

    cfg = json.loads((run / "summary.json").read_text())["config"]
    out.mkdir(parents=True, exist_ok=True)
    for name in NEED[2:]:
        if name != CHECKPOINT[args.model]:
            shutil.copy2(run / name, out / name)
    if not (out / "data").exists():
        (out / "data").symlink_to((run / "data").resolve(), target_is_directory=True)
    data = mode_selector_data(TrajectoryDataset(run / "data"), gt_threshold=cfg["gt_threshold"],
                              balance=cfg["balance"], min_share=cfg.get("min_share"),
                              ways=cfg.get("balance_ways", "visual"), min_way_share=cfg.get("min_way_share"))
    V, Do = data.get(keys.OBS_FEATURES).shape[-2:]
    spatial = args.decoder == "spatial"
    sizes = dict(num_views=V, obs_dim=Do, embedding_dim=data.get(keys.TASK_EMBEDDING).shape[-1],
                 num_clusters=cfg["clusters"], spatial_grid=pixel_grid(Do) if spatial else None)
    steps = cfg["mode_selector_steps"] if args.steps is None else args.steps
    train = TrainConfig(steps=steps, batch_size=args.batch_size, lr=1e-3, seed=args.seed, progress=False, device="cpu")
    res = {"run": str(run), "out": str(out), "model": args.model, "seed": args.seed, "decoder": args.decoder,
           "steps": steps, "batch_size": args.batch_size}
    t = time.perf_counter()
    if args.model == "vqvae":
        model, _ = train_vqvae_mode_selector(data, config=VQVAEConfig(**sizes, decoder="spatial" if spatial else "mlp"),
                                             train=train, checkpoint=out / CHECKPOINT["vqvae"])
        res |= {"train_s": round(time.perf_counter() - t, 1), "vqvae": evaluate_vqvae_mode_selector(model, data)}
    else:
        coverage_weight = cfg.get("mode_selector_coverage", 1.0) if args.coverage_weight is None else args.coverage_weight
        model, _ = train_mode_selector(
            data, config=ModeSelectorConfig(**sizes, decoder="spatial" if spatial else "transformer",
                                            prior_observation=not args.no_prior_observation,
                                            prior_latent=not args.no_prior_latent),
            train=train, checkpoint=out / CHECKPOINT["cgmvae"], coverage_weight=coverage_weight,
            coverage_anchor=anchor, obs_noise=obs_noise)
        res |= {"coverage_anchor": anchor, "obs_noise": obs_noise, "coverage_weight": coverage_weight,
                "prior_observation": not args.no_prior_observation, "prior_latent": not args.no_prior_latent,
                "train_s": round(time.perf_counter() - t, 1),
                "mode_selector": evaluate_mode_selector(model, data)}
    print(json.dumps(res) if args.json else json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()

"""Retrain only a pipeline run's CGMVAE mode selector, with another coverage anchor, noise or seed.

Copies the run's other checkpoints (the VQ-VAE and both action predictors) into ``--out``, links its
``data/``, and trains ``mode_selector.pt`` there on the data the pipeline trained it on (the run's
``summary.json`` config: balance, ways, min_share, min_way_share, clusters, steps), so that
``actaim2 evaluate policy --run OUT --methods actaim2 --objects ...`` measures the mode selector alone.
Prints JSON: the options and ``evaluate_mode_selector``'s report (its ``direction_agreement`` too).

    .venv/bin/python benchmarks/retrain_mode_selector.py --run outputs/six4 --out outputs/six4_ga \\
        --coverage-anchor global --seed 0
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

NEED = ("data", "summary.json", "vqvae.pt", "action_predictor.pt", "action_predictor_no_mode.pt")


def main(argv=None) -> dict:
    from actaim2.objectives.gmvae import COVERAGE_ANCHORS, check_obs_noise

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a finished pipeline output folder")
    p.add_argument("--out", required=True, help="the new run folder (its mode_selector.pt is resumed if there)")
    p.add_argument("--coverage-anchor", choices=COVERAGE_ANCHORS, default="scene")
    p.add_argument("--obs-noise", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="only the JSON, on one line")
    args = p.parse_args(argv)
    run, out = Path(args.run), Path(args.out)
    missing = [str(run / n) for n in NEED if not (run / n).exists()]
    if missing:
        p.error(f"--run {run}: not a finished pipeline run, missing {missing}")
    if out.resolve() == run.resolve():
        p.error("--out must be another folder than --run (its mode selector would be overwritten)")
    try:
        check_obs_noise(args.obs_noise, "--obs-noise")
    except ValueError as e:
        p.error(str(e))

    from actaim2 import keys
    from actaim2.collectors.dataset import TrajectoryDataset
    from actaim2.collectors.training_data import mode_selector_data
    from actaim2.modules.mode_selector import (
        ModeSelectorConfig,
        evaluate_mode_selector,
        train_mode_selector,
    )
    from actaim2.training import TrainConfig

    cfg = json.loads((run / "summary.json").read_text())["config"]
    out.mkdir(parents=True, exist_ok=True)
    for name in NEED[2:]:
        shutil.copy2(run / name, out / name)
    if not (out / "data").exists():
        (out / "data").symlink_to((run / "data").resolve(), target_is_directory=True)
    data = mode_selector_data(TrajectoryDataset(run / "data"), gt_threshold=cfg["gt_threshold"],
                              balance=cfg["balance"], min_share=cfg.get("min_share"),
                              ways=cfg.get("balance_ways", "visual"), min_way_share=cfg.get("min_way_share"))
    V, Do = data.get(keys.OBS_FEATURES).shape[-2:]
    t = time.perf_counter()
    model, _ = train_mode_selector(
        data, config=ModeSelectorConfig(num_views=V, obs_dim=Do, embedding_dim=data.get(keys.TASK_EMBEDDING).shape[-1],
                                        num_clusters=cfg["clusters"]),
        train=TrainConfig(steps=cfg["mode_selector_steps"], batch_size=64, lr=1e-3, seed=args.seed, progress=False,
                          device="cpu"),
        checkpoint=out / "mode_selector.pt", coverage_weight=cfg.get("mode_selector_coverage", 1.0),
        coverage_anchor=args.coverage_anchor, obs_noise=args.obs_noise)
    res = {"run": str(run), "out": str(out), "coverage_anchor": args.coverage_anchor, "obs_noise": args.obs_noise,
           "seed": args.seed, "train_s": round(time.perf_counter() - t, 1),
           "mode_selector": evaluate_mode_selector(model, data)}
    print(json.dumps(res) if args.json else json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()

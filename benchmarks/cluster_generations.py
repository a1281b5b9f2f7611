"""Which way each cluster's generated task embedding asks an object to move: a validation diagnostic of a run's
mode selectors.

For each object, the scene is reset (robot hidden, as the policy's O_init) and each mode selector (the CGMVAE
``mode_selector.pt`` and the VQ-VAE ``vqvae.pt``) generates each cluster's embedding: its mean and
``--draws`` draws (torch seeded with ``--seed``). Each generation is labelled by its nearest real embedding
(cosine) among the successes of the run's training objects of the same category: that embedding's
ground-truth mode and its object's instance (``"0+:1"``: joint 0 opened, on instance 1). The labels are read for this
diagnosis only; no model reads them. So it tells apart a mode selector that never asks for a way from an
action predictor that does not execute what it is asked (the README's "Pooling the task embedding for the
action predictors": on door:5 two clusters of eight asked for openings, and every episode closed).

Prints JSON: ``{"cgmvae" | "vqvae": {object: {"clusters": [[mean label, draw labels ...] per cluster],
"by_mean": {mode: clusters}}}}``, and ``"skipped"``: objects whose category has no labelled success.

    .venv/bin/python benchmarks/cluster_generations.py --run outputs/six4 --objects door:5 storage_furniture:5
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

#: what a run folder needs for this diagnostic
NEED = ("data", "mode_selector.pt", "vqvae.pt")


def nearest_labels(generated, real, labels: list[str]) -> list[str]:
    """The label of each generation's nearest real embedding by cosine: ``generated`` ``[G, ...]``, ``real``
    ``[N, ...]`` (flattened after the first dimension), ``labels`` N strings."""
    import torch
    from torch.nn.functional import normalize

    if len(labels) != real.shape[0] or real.shape[0] == 0:
        raise ValueError(f"nearest_labels needs one label per real embedding and at least one, got {len(labels)} "
                         f"for {real.shape[0]}")
    sim = normalize(generated.flatten(1).float(), dim=1) @ normalize(real.flatten(1).float(), dim=1).T
    return [labels[int(i)] for i in torch.argmax(sim, 1)]


def mode_label(mode: int, obj: str) -> str:
    """``"0+:1"``: the joint and direction of a validation mode (2 j: +, 2 j + 1: -) and the object's instance."""
    return f"{mode // 2}{'+-'[mode % 2]}:{obj.split(':')[-1]}"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a pipeline output folder (its data and both mode selectors)")
    p.add_argument("--objects", nargs="+", default=None, help="default: the run's training objects")
    p.add_argument("--draws", type=int, default=3, help="draws per cluster besides its mean (default 3)")
    p.add_argument("--camera-size", type=int, default=128, help="as `actaim2 evaluate policy` (default 128)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    run = Path(args.run)
    missing = [n for n in NEED if not (run / n).exists()]
    if missing:
        p.error(f"{run} lacks {missing}: run `actaim2 pipeline --out {run}` first")
    if args.draws < 0:
        p.error(f"--draws must be 0 or more, got {args.draws}")

    import torch

    from actaim2 import keys
    from actaim2.collectors.dataset import TrajectoryDataset
    from actaim2.collectors.iterative import make_collection_env
    from actaim2.collectors.training_data import mode_selector_data, mode_selector_objects
    from actaim2.modules.encoders import MultiViewEncoder, make_image_encoder
    from actaim2.modules.mode_selector import load_mode_selector
    from actaim2.modules.vqvae import load_vqvae_mode_selector

    ds = TrajectoryDataset(run / "data", create=False)
    data = mode_selector_data(ds)
    names = mode_selector_objects(ds)  # what data's ("validation", "object") indexes
    objs = [names[i] for i in data.get((keys.VALIDATION, "object")).tolist()]
    modes = data.get((keys.VALIDATION, "mode")).tolist()
    real = data.get(keys.TASK_EMBEDDING)
    models = {"cgmvae": load_mode_selector(run / "mode_selector.pt"), "vqvae": load_vqvae_mode_selector(run / "vqvae.pt")}
    encoder = MultiViewEncoder(make_image_encoder("pixels"))
    out: dict = {name: {} for name in models}
    skipped = []
    for obj in args.objects or names:
        keep = [i for i, (o, m) in enumerate(zip(objs, modes, strict=True))
                if o.split(":")[0] == obj.split(":")[0] and m >= 0]
        if not keep:
            skipped.append(obj)  # no labelled success of its category to compare with
            continue
        labels = [mode_label(modes[i], objs[i]) for i in keep]
        env = make_collection_env(obj, camera_size=args.camera_size, stepwise=True)
        try:
            td = env.reset()
        finally:
            env.close()
        feats = encoder(td.get((keys.OBS_INIT, keys.RGB)), td.get((keys.OBS_INIT, keys.DEPTH)))
        for name, model in models.items():
            K = model.config.num_clusters
            with torch.no_grad(), torch.random.fork_rng(devices=[]):
                torch.manual_seed(args.seed)
                gens = [model.generate(feats, torch.tensor([k]), sample=s)
                        for k in range(K) for s in [False] + [True] * args.draws]
            lab = nearest_labels(torch.cat(gens), real[keep], labels)
            rows = [lab[k * (1 + args.draws):(k + 1) * (1 + args.draws)] for k in range(K)]
            out[name][obj] = {"clusters": rows, "by_mean": dict(Counter(r[0].split(":")[0] for r in rows))}
    if skipped:
        out["skipped"] = skipped
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()

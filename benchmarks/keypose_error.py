"""How far a pipeline run's action predictor puts each key pose from the recorded one, on its own training samples.

For each object of the run and each key-pose stage (0 initiation to 3 manipulating), the median
distance (cm) between the predicted and the recorded position, over the samples the pipeline
trained the predictor on (each visual way's moves of at least ``--min-share`` of its largest, as
``PipelineConfig.categories()`` trains; 0 for every success). The views are rendered at the
predictor's own size and points (``ActionPredictorConfig.image_size``, ``view_points``). Prints JSON.

``--colour`` also predicts every sample from its views recoloured (validation only: how much the
predictor leans on the colours of the instances it was trained on, which a new instance of the
category does not share), and reports each stage's median over all samples under ``by_colour``:
``as_is`` (the views as rendered), ``gray`` (each point's RGB replaced by its mean), ``swap`` (RGB
read as BGR), ``dark`` (RGB times 0.6) and ``none`` (RGB zeroed; depth, coordinates and occupancy kept).

    .venv/bin/python benchmarks/keypose_error.py --run outputs/fs2 --json
    .venv/bin/python benchmarks/keypose_error.py --run outputs/six4 --colour as_is gray swap dark none
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: ``--colour``'s recolourings of the views' RGB channels (see the module docstring)
COLOURS = ("as_is", "gray", "swap", "dark", "none")


def recolour(views, how: str):
    """``views`` ``[B, V, 10, S, S]`` (channels ``VIEW_CHANNELS``) with the RGB of their occupied pixels
    changed as ``how`` (one of :data:`COLOURS`) says; a new tensor, the other channels as they were."""
    import torch

    from actaim2.envs.geometry import VIEW_CHANNELS

    if how not in COLOURS:
        raise ValueError(f"recolour: {how!r} is not one of {COLOURS}")
    rgb, occupied = views[:, :, :3], VIEW_CHANNELS.index("occupancy")
    new = {"as_is": rgb, "gray": rgb.mean(2, keepdim=True).expand_as(rgb), "swap": rgb.flip(2),
           "dark": rgb * 0.6, "none": torch.zeros_like(rgb)}[how]
    out = views.clone()
    out[:, :, :3] = torch.where(views[:, :, occupied:occupied + 1] > 0, new, rgb)  # empty pixels stay 0
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a pipeline output folder (data/ and action_predictor.pt)")
    p.add_argument("--min-share", type=float, default=0.8)
    p.add_argument("--colour", nargs="+", choices=COLOURS, default=None,
                   help="also predict from the views recoloured so (by_colour: each stage's median, cm)")
    p.add_argument("--json", action="store_true", help="only the JSON, on one line")
    args = p.parse_args(argv)
    run = Path(args.run)
    missing = [str(run / n) for n in ("data", "action_predictor.pt") if not (run / n).exists()]
    if missing:
        p.error(f"--run {run}: not a pipeline run, missing {missing}")

    import torch

    from actaim2 import keys
    from actaim2.collectors.dataset import TrajectoryDataset
    from actaim2.collectors.training_data import action_predictor_data, successful_records
    from actaim2.envs.keypose import NUM_STAGES
    from actaim2.modules.action_predictor import load_action_predictor

    ap = load_action_predictor(run / "action_predictor.pt")
    ds = TrajectoryDataset(run / "data")
    share = args.min_share or None
    recs = successful_records(ds, min_share=share)
    data = action_predictor_data(ds, ap.config.ortho_views(), num_points=ap.config.view_points, progress=False,
                                 min_share=share)
    def errors(samples):
        with torch.no_grad():
            pred = torch.cat([ap.predict_keypose(samples[i:i + 64]) for i in range(0, samples.shape[0], 64)])
        return (pred[:, :3] - samples.get(keys.ACTION)[:, :3]).norm(dim=-1)

    err = errors(data)
    objects = [recs[int(r)]["object"] for r in data.get((keys.VALIDATION, "record"))]
    stage = data.get(keys.STAGE)

    def stage_medians(e, among=True):  # each stage's median error (cm) over the samples ``among`` selects
        return {f"stage{s}": round(float(e[among & (stage == s)].median()) * 100, 2) for s in range(NUM_STAGES)}

    per_object = {obj: stage_medians(err, torch.tensor([o == obj for o in objects])) for obj in sorted(set(objects))}
    out = {"run": str(run), "image_size": ap.config.image_size, "view_points": ap.config.view_points,
           "samples": int(data.shape[0]), "median_error_cm": per_object}
    if args.colour:
        out["by_colour"] = {}
        for how in args.colour:
            e = err if how == "as_is" else errors(data.clone(False).set(keys.ORTHO_VIEWS,
                                                                          recolour(data.get(keys.ORTHO_VIEWS), how)))
            out["by_colour"][how] = stage_medians(e)
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()

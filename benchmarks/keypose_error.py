"""How far a pipeline run's action predictor puts each key pose from the recorded one, on its own training samples.

For each object of the run and each key-pose stage (0 initiation to 3 manipulating), the median
distance (cm) between the predicted and the recorded position, over the samples the pipeline
trained the predictor on (each visual way's moves of at least ``--min-share`` of its largest, as
``PipelineConfig.categories()`` trains; 0 for every success). The views are rendered at the
predictor's own size and points (``ActionPredictorConfig.image_size``, ``view_points``). Prints JSON.

    .venv/bin/python benchmarks/keypose_error.py --run outputs/fs2 --json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, help="a pipeline output folder (data/ and action_predictor.pt)")
    p.add_argument("--min-share", type=float, default=0.8)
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
    with torch.no_grad():
        pred = torch.cat([ap.predict_keypose(data[i:i + 64]) for i in range(0, data.shape[0], 64)])
    err = (pred[:, :3] - data.get(keys.ACTION)[:, :3]).norm(dim=-1)
    objects = [recs[int(r)]["object"] for r in data.get((keys.VALIDATION, "record"))]
    stage = data.get(keys.STAGE)
    per_object = {}
    for obj in sorted(set(objects)):
        mine = torch.tensor([o == obj for o in objects])
        per_object[obj] = {f"stage{s}": round(float(err[mine & (stage == s)].median()) * 100, 2)
                           for s in range(NUM_STAGES)}
    out = {"run": str(run), "image_size": ap.config.image_size, "view_points": ap.config.view_points,
           "samples": int(data.shape[0]), "median_error_cm": per_object}
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()

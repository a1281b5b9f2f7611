"""Training throughput and inference latency of the action predictor at its default (CPU) size.

Prints JSON: ``train_samples_per_s`` (forward + backward + optimiser step, batch 16) and
``inference_ms`` (one full four-key-pose prediction for one observation, batch 1, decoding
included), with ``baseline_matmul_gflops`` measured in the same process for scale.

    .venv/bin/python benchmarks/action_predictor.py --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--paper", action="store_true", help="the paper's size instead of the CPU default")
    args = p.parse_args(argv)

    from actaim2 import keys
    from actaim2.modules.action_predictor import (
        ActionPredictor,
        ActionPredictorConfig,
        synthetic_keypose_data,
    )
    from actaim2.objectives import ActionPredictorLoss

    cfg = ActionPredictorConfig.paper() if args.paper else ActionPredictorConfig()
    model = ActionPredictor(cfg)
    loss = ActionPredictorLoss(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    data = synthetic_keypose_data(args.batch, config=cfg, scenes=2)

    def train_step():
        losses = loss(data)
        total = sum(losses.values())
        opt.zero_grad()
        total.backward()
        opt.step()

    train_step()
    t = time.perf_counter()
    for _ in range(args.steps):
        train_step()
    train_s = (time.perf_counter() - t) / args.steps

    model.eval()
    views, emb = data[:1][keys.ORTHO_VIEWS], data[:1][keys.TASK_EMBEDDING]
    model.predict_trajectory(views, emb)
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        model.predict_trajectory(views, emb)
        times.append(time.perf_counter() - t)
    a = torch.randn(512, 512)
    t = time.perf_counter()
    for _ in range(20):
        a @ a
    gflops = 20 * 2 * 512**3 / (time.perf_counter() - t) / 1e9
    res = {
        "benchmark": "action_predictor",
        "config": "paper" if args.paper else "cpu-default",
        "image_size": cfg.image_size,
        "parameters": sum(p.numel() for p in model.parameters()),
        "batch": args.batch,
        "train_samples_per_s": round(args.batch / train_s, 2),
        "inference_ms": round(1000 * statistics.median(times), 2),
        "goal_inference_ms": 200,
        "torch_threads": torch.get_num_threads(),
        "baseline_matmul_gflops": round(gflops, 1),
    }
    print(json.dumps(res, indent=None if args.json else 2))
    return res


if __name__ == "__main__":
    main()

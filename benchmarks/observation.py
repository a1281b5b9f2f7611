"""Cost of the observation transforms relative to rendering, measured in one process.

Prints JSON: ``render_s`` (one 5-camera RGB-D capture), ``fuse_s`` (FusedPointCloud),
``ortho_s`` (OrthographicViews) and ``ratio = (fuse_s + ortho_s) / render_s``.

    .venv/bin/python benchmarks/observation.py --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--object", default="storage_furniture:0")
    p.add_argument("--size", type=int, default=128, help="camera width and height")
    p.add_argument("--cameras", type=int, default=5)
    p.add_argument("--points", type=int, default=16384)
    p.add_argument("--view-size", type=int, default=64)
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))

    from actaim2 import keys
    from actaim2.envs import FusedPointCloud, ManiSkillEnv, OrthographicViews

    env = ManiSkillEnv("ActAIM2-Articulated-v1", object=args.object, obs_mode="rgbd", camera_width=args.size,
                       camera_height=args.size, num_cameras=args.cameras, include_validation=False)
    env.reset()
    bounds = env.base_env.workspace_bounds()
    fuse = FusedPointCloud(num_points=args.points, bounds=bounds)
    ortho = OrthographicViews(bounds=bounds, image_size=args.view_size)
    for _ in range(3):  # warm-up: shaders, allocator
        cap = env.capture()
        ortho(fuse(cap.clone()))
    render_s = _median_time(env.capture, args.repeats)
    cap = env.capture()
    fuse_s = _median_time(lambda: fuse(cap.clone()), args.repeats)
    fused = fuse(cap.clone())
    ortho_s = _median_time(lambda: ortho(fused.clone()), args.repeats)
    views = ortho(fused.clone())[keys.ORTHO_VIEWS]
    env.close()
    res = {
        "benchmark": "observation",
        "object": args.object,
        "cameras": args.cameras,
        "camera_size": args.size,
        "points": args.points,
        "view_size": args.view_size,
        "views": int(views.shape[1]),
        "torch_threads": torch.get_num_threads(),
        "render_s": round(render_s, 5),
        "fuse_s": round(fuse_s, 5),
        "ortho_s": round(ortho_s, 5),
        "ratio": round((fuse_s + ortho_s) / render_s, 4),
        "goal_ratio": 0.10,
    }
    print(json.dumps(res, indent=None if args.json else 2))
    return res


if __name__ == "__main__":
    main()

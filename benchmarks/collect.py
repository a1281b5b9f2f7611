"""Seconds per key-pose trajectory against the floor of its captures and physics steps alone.

``traj_s``: one trajectory through :class:`~actaim2.envs.KeyPoseEnv` (reset + one step:
2 + 5 five-camera captures, the primitive's waypoints, IK and control), with a uniform
random key-pose policy, appended to a :class:`~actaim2.collectors.TrajectoryDataset` as the
collection loop does. ``floor_s``: the same number of captures (robot visible / hidden
alike) and physics steps alone, measured in the same run. ``ratio = traj_s / floor_s``;
``ratio_without_integrity`` leaves out the time the appends spent on the records' checksums
(``integrity_s``, measured by recomputing them on the written records).

    .venv/bin/python benchmarks/collect.py --json --trajectories 10
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--trajectories", type=int, default=10)
    p.add_argument("--object", default="storage_furniture:0")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--cameras", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from actaim2 import keys
    from actaim2.collectors import TrajectoryDataset, UniformKeyPosePolicy
    from actaim2.collectors.dataset import record_integrity
    from actaim2.envs import KeyPoseEnv

    env = KeyPoseEnv(args.object, camera_width=args.size, camera_height=args.size, num_cameras=args.cameras,
                     include_validation=False)
    policy = UniformKeyPosePolicy(env.base_env.workspace_bounds(margin=0.05), seed=args.seed)
    base, prim = env.base_env, env.primitive
    td = policy(env.reset())  # warm-up (shaders)
    env.step(td)

    tmp = tempfile.TemporaryDirectory(prefix="actaim2-bench-collect-")
    dataset = TrajectoryDataset(tmp.name)
    steps0, visible, hidden = prim.control_steps, 0, 0
    t = time.perf_counter()
    for i in range(args.trajectories):
        td = env.step(policy(env.reset()))
        dataset.append(td.select(keys.OBS_INIT, keys.ACTION, "next")[0].clone(), {"trajectory": i})
        visible += 1 + 4
        hidden += 1 + 1
    traj_s = (time.perf_counter() - t) / args.trajectories
    t = time.perf_counter()
    for rid in dataset.ids():
        record_integrity(Path(dataset.records_dir) / rid)
    integrity_s = (time.perf_counter() - t) / args.trajectories
    tmp.cleanup()
    physics_steps = (prim.control_steps - steps0) * base.sim_freq // base.control_freq

    t = time.perf_counter()
    for _ in range(physics_steps):
        base.scene.step()
    physics_s = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(visible):
        base.capture_sensors(hide_robot=False)
    for _ in range(hidden):
        base.capture_sensors(hide_robot=True)
    capture_s = time.perf_counter() - t
    floor_s = (physics_s + capture_s) / args.trajectories
    valid = float(td.get(keys.ACTION).isfinite().float().mean())
    env.close()
    res = {
        "benchmark": "collect",
        "object": args.object,
        "trajectories": args.trajectories,
        "cameras": args.cameras,
        "camera_size": args.size,
        "captures_per_trajectory": (visible + hidden) // args.trajectories,
        "physics_steps_per_trajectory": physics_steps // args.trajectories,
        "traj_s": round(traj_s, 4),
        "floor_s": round(floor_s, 4),
        "floor_capture_s": round(capture_s / args.trajectories, 4),
        "floor_physics_s": round(physics_s / args.trajectories, 4),
        "integrity_s": round(integrity_s, 4),
        "ratio": round(traj_s / floor_s, 4),
        "ratio_without_integrity": round((traj_s - integrity_s) / floor_s, 4),
        "goal_ratio": 1.3,
        "finite_actions": valid,
    }
    print(json.dumps(res, indent=None if args.json else 2))
    return res


if __name__ == "__main__":
    main()

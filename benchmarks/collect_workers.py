"""Trajectories per second of the collection loop's collectors with 1 and with 2 workers.

Both runs use what ``actaim2 collect`` uses: :func:`~actaim2.collectors.iterative.make_collection_env`
and the loop's :class:`~actaim2.collectors.MixedSampler` (random + grasp heuristic), through an
in-process torchrl ``Collector`` for one worker and a ``MultiSyncCollector`` for two (each
worker rendering on its share of the cores, as ``collect`` does). ``--distributed`` adds a
run of two workers behind torchrl's ``DistributedSyncCollector`` (``collect --backend
distributed``), reported as ``speedup_distributed``. Throughput is
measured after the first batch (start-up, shader warm-up and process spawning are reported apart).
``speedup = traj_per_s(2) / traj_per_s(1)``, both measured in this process' run.

Both runs execute the same draws: the sampler is reseeded before each draw from the
draw's index modulo ``trajectories / 2``, so one worker runs that cycle of key poses
twice and each of two workers runs it once. (Draws from streams of their own would
give each run other key poses, and an unreachable pose ends a trajectory early, so
the content would move the ratio as well as the workers.) Every process, the main
one included, reseeds its copy, so no worker draws its own stream; ``draws_checksum``
(the sum of the timed draws' positions) lets one check that the runs drew alike.

    .venv/bin/python benchmarks/collect_workers.py --json --trajectories 32 --repeats 3

This machine is a VM whose hypervisor lends its cores to others at times; each run
reports the share of CPU time taken that way while it was timed (``cpu_steal``), and
``--repeats`` gives the median speed-up of several pairs of runs.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import time

from tensordict.nn import TensorDictModuleBase


def _cpu_times() -> tuple[int, int]:
    """(all, steal) jiffies of the machine from ``/proc/stat`` ((0, 0) where there is none)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return sum(v), (v[7] if len(v) > 7 else 0)


class Cycled(TensorDictModuleBase):
    """``policy`` reseeded before each call from the call's index modulo ``period`` (one cycle of draws)."""

    def __init__(self, policy, period: int, seed: int):
        super().__init__()
        self.inner, self.in_keys, self.out_keys = policy, list(policy.in_keys), list(policy.out_keys)
        self.period, self.seed, self.calls = period, seed, 0

    def forward(self, tensordict):
        self.inner.reseed(self.seed * 100003 + self.calls % self.period)
        self.calls += 1
        return self.inner(tensordict)


def _run(workers: int, n: int, args, backend: str = "multiprocess") -> dict:
    from torchrl.collectors import Collector, MultiSyncCollector

    from actaim2 import keys
    from actaim2.collectors import use_file_system_sharing
    from actaim2.collectors.iterative import (
        CollectionConfig,
        distributed_collector,
        make_collection_env,
        make_sampler,
        render_threads,
        stop_distributed_collector,
    )
    from actaim2.envs.task import workspace_bounds_of

    cfg = CollectionConfig(camera_size=args.size, num_cameras=args.cameras, num_points=args.points)
    env_fn = functools.partial(make_collection_env, args.object, camera_size=args.size, num_cameras=args.cameras,
                               num_points=args.points, render_threads=render_threads(workers))
    policy = Cycled(make_sampler(workspace_bounds_of(args.object, margin=0.05), cfg, seed=args.seed),
                     period=n // 2, seed=args.seed)
    t0 = time.perf_counter()
    if workers == 1:
        col = Collector(env_fn(), policy, frames_per_batch=1, total_frames=-1)
    elif backend == "distributed":
        col = distributed_collector(env_fn, policy, workers=workers, total_frames=workers * (n // workers + 3))
    else:
        use_file_system_sharing()
        from torchrl.weight_update import SharedMemWeightSyncScheme

        col = MultiSyncCollector([env_fn] * workers, policy, frames_per_batch=workers, total_frames=-1,
                                 weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})  # as the loop
    it = iter(col)
    next(it)
    t1 = time.perf_counter()
    cpu0 = _cpu_times()
    got, checksum = 0, 0.0
    while got < n:
        batch = next(it)
        got += batch.numel()
        checksum += float(batch.get(keys.ACTION)[..., :3].double().sum())  # the multiset of draws, order aside
    t2 = time.perf_counter()
    cpu1 = _cpu_times()
    if backend == "distributed":
        stop_distributed_collector(col)
    else:
        col.shutdown()
    return {"workers": workers, "backend": backend, "trajectories": got, "startup_s": round(t1 - t0, 2),
            "traj_per_s": round(got / (t2 - t1), 4), "draws_checksum": round(checksum, 4),
            # the share of this machine's CPU time its hypervisor gave to others while timing
            "cpu_steal": round((cpu1[1] - cpu0[1]) / max(cpu1[0] - cpu0[0], 1), 4)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--trajectories", type=int, default=16, help="timed trajectories per run (after the first batch)")
    p.add_argument("--object", default="storage_furniture:0")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--cameras", type=int, default=5)
    p.add_argument("--points", type=int, default=16384)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--distributed", action="store_true", help="also time 2 workers behind DistributedSyncCollector")
    p.add_argument("--repeats", type=int, default=1,
                   help="pairs of runs (1 worker, then 2); the reported speed-up is the median of the pairs'")
    args = p.parse_args(argv)
    if args.trajectories < 2 or args.trajectories % 2:
        p.error(f"--trajectories must be an even number >= 2 (one cycle of draws per worker), got {args.trajectories}")

    if args.repeats < 1:
        p.error(f"--repeats must be at least 1, got {args.repeats}")

    pairs = [(_run(1, args.trajectories, args), _run(2, args.trajectories, args)) for _ in range(args.repeats)]
    speedups = [round(two["traj_per_s"] / one["traj_per_s"], 3) for one, two in pairs]
    one, two = pairs[-1]
    res = {"benchmark": "collect_workers", "object": args.object, "camera_size": args.size, "cameras": args.cameras,
           "cpu_count": os.cpu_count(), "one_worker": one, "two_workers": two,
           "speedup": round(statistics.median(speedups), 3), "speedups": speedups, "goal_speedup": 1.7,
           "same_draws": all(abs(a["draws_checksum"] - b["draws_checksum"]) < 1e-3 for a, b in pairs)}
    if args.repeats > 1:
        res["runs"] = [{"one_worker": a, "two_workers": b} for a, b in pairs]
    if args.distributed:
        dist = _run(2, args.trajectories, args, backend="distributed")
        res.update(two_workers_distributed=dist, speedup_distributed=round(dist["traj_per_s"] / one["traj_per_s"], 3))
    print(json.dumps(res, indent=None if args.json else 2))
    return res


if __name__ == "__main__":
    main()

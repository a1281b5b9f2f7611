"""Which modes the privileged scripted interactions move, per object and object density (validation only).

For each ``--densities`` value (kg/m^3, the mass of object links without an ``<inertial>``, the env's ``object_density``;
default :data:`~actaim2.envs.task.OBJECT_DENSITY`), every object's
:func:`~actaim2.envs.scripted.interaction_catalog` is tried once by
:func:`~actaim2.collectors.success_eval.workable_interactions` (each part moved to its limit
from the middle; kept when its joint moves by ``--min-change`` of its range the asked way).
Prints JSON: per density, each object's working modes (``"0+"``: joint 0 opened) and the count
per category. The scripted key poses read ground truth: this measures what the simulation lets
the arm do, not a sampler.

    .venv/bin/python experiments/scripted_modes.py --objects refrigerator:1 door:1 --densities 1000 300
    .venv/bin/python experiments/scripted_modes.py --all   # every procedural object (about 25 minutes)
"""

from __future__ import annotations

import argparse
import json
from collections import Counter


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--objects", nargs="+", default=["refrigerator:1", "refrigerator:0", "door:1"])
    p.add_argument("--all", action="store_true", help="every procedural object (overrides --objects)")
    p.add_argument("--densities", nargs="+", type=float, default=[1000.0, 300.0])
    p.add_argument("--min-change", type=float, default=0.3)
    p.add_argument("--camera-size", type=int, default=64)
    p.add_argument("--json", action="store_true", help="only the JSON, on one line")
    args = p.parse_args(argv)
    if any(d <= 0 for d in args.densities):
        p.error(f"--densities must be positive, got {args.densities}")

    from actaim2.collectors.success_eval import workable_interactions
    from actaim2.envs import KeyPoseEnv
    from actaim2.envs.objects import list_procedural
    from actaim2.envs.scripted import interaction_catalog

    objects = [f"{c}:{i}" for c, i in list_procedural()] if args.all else args.objects
    out: dict = {"objects": objects, "min_change": args.min_change, "densities": {}}
    for density in args.densities:
        per_object, per_category = {}, Counter()
        for obj in objects:
            env = KeyPoseEnv(obj, camera_width=args.camera_size, camera_height=args.camera_size, object_density=density)
            try:
                base = env.base_env
                asset, placement = base.assets[0], base.placements[0]
                names = [j.name for j in asset.joints]
                ok = workable_interactions(env, interaction_catalog(asset, placement), min_change=args.min_change)
            finally:
                env.close()
            modes = sorted({f"{names.index(s['joint_name'])}{'+' if s['direction'] > 0 else '-'}" for s in ok})
            per_object[obj] = {"modes": modes, "possible": 2 * len(names)}
            per_category[obj.split(":")[0]] += len(modes)
            if not args.json:
                print(f"density {density:g}: {obj} {modes} of {2 * len(names)}", flush=True)
        out["densities"][f"{density:g}"] = {"objects": per_object, "by_category": dict(per_category),
                                            "total": sum(per_category.values())}
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()

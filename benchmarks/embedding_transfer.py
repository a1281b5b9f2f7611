"""Whether task embeddings tell a way of moving on one instance of a category from the same way on another: a
validation diagnostic of the frozen image encoder behind the task embedding.

Each labelled success of ``--data`` (its largest joint change at least ``--gt-threshold`` of the range; the ground
truth is read for this diagnosis only, no model reads it) is a query, and its candidates are ``--data``'s successes
on the *other* instances of its category (one instance left out at a time). With ``--heldout`` the queries are that
dataset's successes instead, and the candidates all of ``--data``'s of the same category (training instances for
new ones). Each direction among the candidates (``+``: the joint's value grew, ``-``: it fell) scores the mean
cosine of its ``--neighbours`` nearest candidates to the query, and the better scoring direction is the query's
guess, so a direction's count among the candidates does not vote. The score is the balanced accuracy of the
guesses (the mean, over the two directions, of the share of that direction's queries guessed right): 0.5 is
chance, whatever the data's lean to one direction.

Each reading is what a model could read of the embedding, each camera's part over its root mean square
(``condition_input``'s direction) before the cosine:

- ``whole``: the embedding as it is (``ActionPredictorConfig(embedding_pool=0)``);
- ``pool4``, ``pool2``, ``pool1``: each camera's pixel grid area-averaged to 4 x 4, 2 x 2, 1 x 1 cells
  (``embedding_pool``; needs the ``pixels`` encoder);
- ``depth``: the sign of each camera's mean depth change alone (``pixels``).

With ``--encoder`` other than ``pixels`` the embeddings are computed again from each record's robot-hidden O_init and
O_final through that encoder (``vgg19``: ImageNet weights where found locally, else random-init; ``vgg19-random``),
and only ``whole`` is read. Prints JSON: per reading ``balanced_accuracy``, ``queries`` and, per query object and
way, the guesses (``"by_way"``: ``{"door:5": {"0+": {"+": 2, "-": 1}}}``).

    .venv/bin/python benchmarks/embedding_transfer.py --data outputs/six4/data
    .venv/bin/python benchmarks/embedding_transfer.py --data outputs/six4/data --heldout outputs/held/data
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

#: the readings of an embedding this benchmark knows, and the encoders whose embeddings it can compute again
READINGS = ("whole", "pool4", "pool2", "pool1", "depth")
PIXEL_READINGS = READINGS[1:]
ENCODERS = ("pixels", "vgg19", "vgg19-random")


def read_embedding(embedding, reading: str):
    """``[N, V, D]`` task embeddings (a part per camera) -> ``[N, F]`` unit vectors: each camera's part of
    ``reading`` (see the module's docstring) over its root mean square, the whole then normalised."""
    from torch.nn.functional import avg_pool2d, normalize

    from actaim2.modules.common import direction_and_log_size
    from actaim2.modules.encoders import pixel_grid

    if reading not in READINGS:
        raise ValueError(f"unknown reading {reading!r}; choose from {READINGS}")
    N, views = embedding.shape[:2]
    parts = embedding.float()
    if reading != "whole":
        c, h, w = pixel_grid(parts.shape[-1])
        grid = parts.reshape(N * views, c, h, w)
        if reading == "depth":
            parts = grid[:, 3:].mean((-1, -2)).reshape(N, views, 1)
        else:
            cells = int(reading[-1])
            parts = avg_pool2d(grid, h // cells).reshape(N, views, -1)
    direction, _ = direction_and_log_size(parts)
    return normalize(direction.flatten(1), dim=1)


def guess_directions(queries, candidates, directions: list[str], allowed, *, neighbours: int = 3) -> list[str | None]:
    """For each query (``[Q, F]`` unit vectors) the direction (``"+"`` or ``"-"``) whose ``neighbours`` nearest allowed
    candidates (``[C, F]``, one direction each; ``allowed`` ``[Q, C]`` bool) have the larger mean cosine; None where no
    candidate is allowed."""
    import torch

    if len(directions) != candidates.shape[0]:
        raise ValueError(f"one direction per candidate: {len(directions)} for {candidates.shape[0]}")
    if neighbours < 1:
        raise ValueError(f"neighbours must be 1 or more, got {neighbours}")
    sim = queries @ candidates.T
    of = {d: torch.tensor([x == d for x in directions], dtype=torch.bool) for d in ("+", "-")}
    out: list[str | None] = []
    for q in range(sim.shape[0]):
        best, guess = None, None
        for d in ("+", "-"):
            keep = allowed[q] & of[d]
            if not keep.any():
                continue
            score = float(sim[q][keep].topk(min(neighbours, int(keep.sum()))).values.mean())
            if best is None or score > best:
                best, guess = score, d
        out.append(guess)
    return out


def balanced_accuracy(truth: list[str], guesses: list[str | None]) -> float | None:
    """The mean over the directions among ``truth`` of the share of its queries guessed right (unguessed: wrong)."""
    shares = []
    for d in sorted(set(truth)):
        idx = [i for i, t in enumerate(truth) if t == d]
        shares.append(sum(guesses[i] == d for i in idx) / len(idx))
    return round(sum(shares) / len(shares), 3) if shares else None


def labelled_successes(ds, gt_threshold: float) -> list[dict]:
    """The dataset's successes whose largest joint change is at least ``gt_threshold`` of the range, each with its
    ``object``, ``way`` (``"0+"``: joint 0 grew) and record ``id``."""
    from actaim2.collectors.training_data import _primary_mode, successful_records

    out = []
    for r in successful_records(ds):
        m = _primary_mode(r["validation"]["delta"], gt_threshold)  # 2 j (+) or 2 j + 1 (-), -1: none
        if m >= 0:
            out.append({"id": r["id"], "object": r["object"], "way": f"{m // 2}{'+-'[m % 2]}"})
    return out


def first_per_way(recs: list[dict], limit: int | None) -> list[dict]:
    """``recs`` with at most ``limit`` of each object's way, the first ones (all where ``limit`` is None)."""
    seen: Counter = Counter()
    out = []
    for r in recs:
        seen[(r["object"], r["way"])] += 1
        if limit is None or seen[(r["object"], r["way"])] <= limit:
            out.append(r)
    return out


def embeddings(ds, recs: list[dict], encoder: str):
    """``[N, V, D]``: the stored task embeddings (``pixels``, what the collection wrote) or ``encoder``'s from each
    record's O_init and O_final."""
    import torch

    from actaim2 import keys

    if encoder == "pixels":
        return torch.stack([ds.load(r["id"]).get(keys.TASK_EMBEDDING).float() for r in recs])
    from actaim2.collectors.success import TaskEmbedder
    from actaim2.modules.encoders import MultiViewEncoder, make_image_encoder

    embed = TaskEmbedder(MultiViewEncoder(make_image_encoder(encoder)))
    out = []
    for r in recs:
        td = ds.load(r["id"]).select(*embed.in_keys).to_tensordict().unsqueeze(0)
        out.append(embed(td).get(keys.TASK_EMBEDDING)[0].float())
    return torch.stack(out)


def transfer(query_recs, query_emb, cand_recs, cand_emb, *, readings, neighbours: int,
             leave_instance_out: bool) -> dict:
    """Per reading, the guesses (embeddings ``[N, V, D]``) of each query's direction among the candidates of its category (of another
    instance where ``leave_instance_out``)."""
    import torch

    allowed = torch.tensor([[c["object"].split(":")[0] == q["object"].split(":")[0]
                             and (not leave_instance_out or c["object"] != q["object"]) for c in cand_recs]
                            for q in query_recs], dtype=torch.bool).reshape(len(query_recs), len(cand_recs))
    directions = [c["way"][-1] for c in cand_recs]
    res = {}
    for reading in readings:
        guesses = guess_directions(read_embedding(query_emb, reading), read_embedding(cand_emb, reading),
                                   directions, allowed, neighbours=neighbours)
        asked = [i for i, g in enumerate(guesses) if g is not None]
        by_way: dict = defaultdict(lambda: defaultdict(Counter))
        for i in asked:
            by_way[query_recs[i]["object"]][query_recs[i]["way"]][guesses[i]] += 1
        res[reading] = {
            "balanced_accuracy": balanced_accuracy([query_recs[i]["way"][-1] for i in asked], [guesses[i] for i in asked]),
            "queries": len(asked),
            "by_way": {o: {w: dict(c) for w, c in sorted(ws.items())} for o, ws in sorted(by_way.items())},
        }
    return res


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="a collection's dataset folder (a pipeline run's data/)")
    p.add_argument("--heldout", default=None, help="another dataset folder: its successes are the queries")
    p.add_argument("--encoder", choices=ENCODERS, default="pixels",
                   help="pixels: the stored embeddings; else computed again from each record's O_init and O_final")
    p.add_argument("--readings", nargs="+", choices=READINGS, default=None,
                   help=f"default: all of {READINGS} with pixels, whole otherwise")
    p.add_argument("--neighbours", type=int, default=3, help="nearest candidates per direction (default 3)")
    p.add_argument("--gt-threshold", type=float, default=0.3, help="a labelled success's least change (default 0.3)")
    p.add_argument("--max-per-way", type=int, default=None,
                   help="at most this many successes of each object's way, the first recorded (default: all)")
    args = p.parse_args(argv)
    readings = tuple(args.readings or (READINGS if args.encoder == "pixels" else ("whole",)))
    if args.encoder != "pixels" and set(readings) & set(PIXEL_READINGS):
        p.error(f"readings {sorted(set(readings) & set(PIXEL_READINGS))} read the pixels encoder's grid; "
                f"with --encoder {args.encoder} only whole")
    if args.neighbours < 1:
        p.error(f"--neighbours must be 1 or more, got {args.neighbours}")
    if args.max_per_way is not None and args.max_per_way < 1:
        p.error(f"--max-per-way must be 1 or more, got {args.max_per_way}")
    folders = [Path(args.data)] + ([Path(args.heldout)] if args.heldout else [])
    for f in folders:
        if not (f / "meta.json").exists():
            p.error(f"{f} is not a collection's dataset folder (no meta.json)")

    metas = [json.loads((f / "meta.json").read_text()) for f in folders]
    for field in ("num_cameras",) + (("encoder",) if args.encoder == "pixels" else ()):
        if len({str(m.get(field)) for m in metas}) > 1:
            p.error(f"--data and --heldout differ in {field} ({metas[0].get(field)} and {metas[1].get(field)}): "
                    "their embeddings do not compare")

    from actaim2.collectors.dataset import TrajectoryDataset

    sets = []
    for f in folders:
        ds = TrajectoryDataset(f, create=False)
        recs = first_per_way(labelled_successes(ds, args.gt_threshold), args.max_per_way)
        if not recs:
            p.error(f"{f} holds no success that moved a joint by {args.gt_threshold} of its range")
        sets.append((recs, embeddings(ds, recs, args.encoder)))
    (cand_recs, cand_emb), (query_recs, query_emb) = sets[0], sets[-1]
    out = {"data": str(folders[0]), "heldout": args.heldout, "encoder": args.encoder, "neighbours": args.neighbours,
           "max_per_way": args.max_per_way,
           "readings": transfer(query_recs, query_emb, cand_recs, cand_emb, readings=readings,
                                neighbours=args.neighbours, leave_instance_out=args.heldout is None)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()

"""Closed-loop episodes judged by the visual filter: EpisodeChange, visual_metrics, and choosing a predictor."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.collectors.iterative import pack_mask
from actaim2.evaluation.closed_loop import evaluate_methods, merge_results
from actaim2.evaluation.visual import EpisodeChange, visual_metrics

DRAWER, DOOR = np.zeros(16, bool), np.zeros(16, bool)
DRAWER[:4], DOOR[8:] = True, True


def _rec(mask, size, depth=-0.01):
    """A change of ``size``: the score and the displacement both ``size`` (the blend is ``size``)."""
    return {"score": size, "change": pack_mask(torch.as_tensor(mask)), "change_depth": depth if mask.any() else 0.0,
            "change_displacement": size}


def _result(episodes: dict) -> dict:
    """A one-object evaluate_methods-shaped result: ``{method: [(visual record or None, joint change)]}``."""
    return {"gt_threshold": 0.3, "objects": {"storage_furniture:0": {
        name: {"deltas": [[d] for _, d in eps], "visual": [r for r, _ in eps]} for name, eps in episodes.items()}}}


def test_visual_metrics_judge_each_episode_against_the_largest_move_of_its_part():
    # the collection saw a full pull of the drawer (1.0) and a full swing of the door (2.0)
    reference = {"storage_furniture:0": [_rec(DRAWER, 1.0), _rec(DOOR, 2.0)]}
    result = _result({
        "a": [(_rec(DRAWER, 0.9), 0.45), (_rec(DOOR, 0.2), 0.05), (None, 0.0)],  # a pull, a nudge, a refused pose
        "b": [(_rec(np.zeros(16, bool), 0.0), 0.0), (_rec(DOOR, 1.9), -0.4)],  # nothing moved; a swing
    })
    out = visual_metrics(result, reference=reference)
    a, b = out["objects"]["storage_furniture:0"]["a"], out["objects"]["storage_furniture:0"]["b"]
    assert a["ssr"] == pytest.approx(1 / 3, abs=1e-4) and b["ssr"] == 0.5
    assert a["unfinished"] == 1 and b["unfinished"] == 0
    assert a["modes"] == b["modes"] == 1 and a["modes_total"] == 2 and a["entropy"] == 0.0
    assert a["validation"] == {"agreement": 1.0, "gt_ssr": pytest.approx(1 / 3, abs=1e-4)}
    assert out["overall"]["b"]["ssr"] == 0.5 and out["overall"]["a"]["n"] == 3
    # without the collection's moves, the door's nudge is judged against b's swing only; a's pull is the largest
    # pull there is, and passes
    alone = visual_metrics(result)["objects"]["storage_furniture:0"]
    assert alone["a"]["ssr"] == pytest.approx(1 / 3, abs=1e-4) and alone["a"]["modes_total"] == 2
    # against a larger pull, a's is a partial one
    bigger = {"storage_furniture:0": [_rec(DRAWER, 2.0)]}
    assert visual_metrics(result, reference=bigger)["objects"]["storage_furniture:0"]["a"]["ssr"] == 0.0


def test_visual_metrics_count_two_directions_of_a_part_as_two_modes_and_spread_entropy_over_them():
    result = _result({"a": [(_rec(DRAWER, 1.0, depth=-0.01), 0.5), (_rec(DRAWER, 0.5, depth=0.01), -0.4)]})
    out = visual_metrics(result)["objects"]["storage_furniture:0"]["a"]
    assert out["modes"] == out["modes_total"] == 2 and out["entropy"] == pytest.approx(1.0) and out["ssr"] == 1.0
    # a push half the size of the pull still passes: each direction is judged against its own largest move
    stricter = visual_metrics(result, ratio=0.9)["objects"]["storage_furniture:0"]["a"]
    assert stricter["ssr"] == 1.0 and visual_metrics(result, ratio=0.9)["ratio"] == 0.9


def test_visual_metrics_need_every_methods_visual_records():
    result = _result({"a": [(_rec(DRAWER, 1.0), 0.5)]})
    del result["objects"]["storage_furniture:0"]["a"]["visual"]
    with pytest.raises(KeyError, match=r"\['a'\].*visual=EpisodeChange"):
        visual_metrics(result)


def _views(depth: float):
    cam2world = torch.eye(4).repeat(1, 2, 1, 1)
    return TensorDict({keys.RGB: torch.full((1, 2, 16, 16, 3), 100, dtype=torch.uint8),
                       keys.DEPTH: torch.full((1, 2, 16, 16, 1), 1.0).index_fill_(2, torch.arange(4), depth),
                       keys.INTRINSICS: torch.tensor([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]]).repeat(1, 2, 1, 1),
                       keys.CAM2WORLD: cam2world}, [1])


def test_episode_change_measures_a_finished_episode_and_not_a_refused_one():
    nxt = TensorDict({keys.OBS_INIT: _views(1.0), keys.OBS_FINAL: _views(0.9), keys.STAGE: torch.tensor([4])}, [1])
    rec = EpisodeChange()(nxt)
    assert rec["score"] > 0 and rec["change_depth"] < 0 and rec["change_displacement"] > 0.05
    assert set(rec) == {"score", "change", "change_depth", "change_displacement"}
    same = EpisodeChange()(nxt.clone().set(keys.OBS_FINAL, _views(1.0)))
    assert same["score"] == 0.0 and same["change_displacement"] == 0.0
    assert EpisodeChange()(nxt.clone().set(keys.STAGE, torch.tensor([2]))) is None  # a key pose was refused
    with pytest.raises(ValueError, match="one episode at a time"):
        EpisodeChange()(torch.stack([nxt[0], nxt[0]]))


class _Drawer:
    """A stepwise env stand-in: one joint, moved by the key pose's first action value times the cluster's sign."""

    def reset(self):
        return TensorDict({}, [1])

    def step(self, td):
        sign = 1.0 - 2.0 * (td.get(keys.CLUSTER).float() % 2)
        delta = (td.get(keys.ACTION)[..., :1] * sign[:, None]).clamp(-0.5, 0.5)
        return td.set("next", TensorDict({keys.GT_DELTA: delta, keys.GT_DOF_MASK: torch.ones(1, 1, dtype=torch.bool)},
                                         [1]))

    def close(self):
        pass


def test_evaluate_methods_keeps_each_episodes_visual_record_and_merge_results_pools_them():
    noisy = {"policy": lambda td: td.set(keys.ACTION, torch.rand(1, 8)), "conditioned": True}

    def seen(nxt):
        return {"delta": float(nxt.get(keys.GT_DELTA))}

    def run(seed, **kw):
        return evaluate_methods(["door:0"], {"actaim2": noisy}, env_fn=lambda o: _Drawer(), num_clusters=2,
                                samples=3, progress=False, seed=seed, **kw)

    a, b = run(0, visual=seen), run(1, visual=seen)
    m = a["objects"]["door:0"]["actaim2"]
    assert [r["delta"] for r in m["visual"]] == pytest.approx([d[0] for d in m["deltas"]])
    assert m["deltas"] == run(0)["objects"]["door:0"]["actaim2"]["deltas"]  # recording draws nothing
    assert "visual" not in run(0)["objects"]["door:0"]["actaim2"]
    merged = merge_results(json.loads(json.dumps(a)), b)["objects"]["door:0"]["actaim2"]
    assert merged["visual"] == m["visual"] + b["objects"]["door:0"]["actaim2"]["visual"]
    assert "visual" not in merge_results(a, run(1))["objects"]["door:0"]["actaim2"]  # one part has none


def test_install_action_predictor_copies_the_choice_and_refuses_to_overwrite_another(tmp_path):
    from actaim2.pipeline import PipelineConfig, candidate_path, install_action_predictor

    run = tmp_path / "run"
    run.mkdir()
    target = run / "action_predictor.pt"
    a, b = candidate_path(target, 0), candidate_path(target, 1)
    assert a.name == "action_predictor.candidate0.pt" and b.name == "action_predictor.candidate1.pt"
    a.write_bytes(b"first training")
    b.write_bytes(b"second training")
    assert install_action_predictor(b, target) == target and target.read_bytes() == b"second training"
    assert install_action_predictor(b, target) == target  # the same choice again: nothing to do
    with pytest.raises(FileExistsError, match="move it away"):
        install_action_predictor(a, target)
    assert target.read_bytes() == b"second training" and not list(run.glob(".*.tmp"))
    with pytest.raises(ValueError, match="action_predictor_candidates"):
        PipelineConfig(action_predictor_candidates=0)

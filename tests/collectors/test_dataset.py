"""The on-disk dataset: atomic appends, clear errors, statistics; collection killed and resumed."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.collectors.dataset import DatasetError, TrajectoryDataset
from actaim2.collectors.iterative import dataset_stats, gt_mode


def _rec(i):
    return TensorDict({keys.ACTION: torch.full((4, 8), float(i)), keys.TASK_EMBEDDING: torch.randn(3, 5)}, [])


def _info(i, obj="door:0", sampler="random", rnd=0, score=0.0, delta=(0.0,)):
    return {"object": obj, "sampler": sampler, "round": rnd, "cluster": -1, "score": score,
            "validation": {"delta": list(delta)}}


def test_append_is_atomic_and_survives_a_killed_writer(tmp_path):
    ds = TrajectoryDataset(tmp_path / "d", meta={"camera_size": 64})
    ids = [ds.append(_rec(i), _info(i)) for i in range(3)]
    assert ids == ["0000000", "0000001", "0000002"]
    # a writer killed mid-record leaves only a folder under .tmp, which is never read
    half = tmp_path / "d" / ".tmp" / "0000003-dead"
    half.mkdir(parents=True)
    (half / "action.memmap").write_bytes(b"\0" * 10)
    again = TrajectoryDataset(tmp_path / "d", meta={"camera_size": 64})
    assert len(again) == 3 and not (tmp_path / "d" / ".tmp").exists()
    assert again.append(_rec(3), _info(3)) == "0000003"
    assert torch.equal(again.load("0000001")[keys.ACTION], torch.full((4, 8), 1.0))
    st = again.stack(again.ids(), select=[keys.ACTION])
    assert st.shape == (4,) and st[keys.ACTION][:, 0, 0].tolist() == [0.0, 1.0, 2.0, 3.0]
    again.save_state({"threshold": 0.1})
    assert TrajectoryDataset(tmp_path / "d").state == {"threshold": 0.1}


def test_dataset_errors_name_the_problem(tmp_path):
    with pytest.raises(DatasetError, match="not an actaim2 dataset"):
        TrajectoryDataset(tmp_path / "none", create=False)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match="not empty"):
        TrajectoryDataset(tmp_path / "busy")
    TrajectoryDataset(tmp_path / "d", meta={"camera_size": 64})
    with pytest.raises(DatasetError, match="camera_size=64"):
        TrajectoryDataset(tmp_path / "d", meta={"camera_size": 128})
    ds = TrajectoryDataset(tmp_path / "d")
    with pytest.raises(ValueError, match="one trajectory"):
        ds.append(TensorDict({"a": torch.zeros(2, 3)}, [2]), _info(0))
    with pytest.raises(KeyError, match="no record"):
        ds.load("0000099")


def test_stats_count_modes_per_joint_and_direction(tmp_path):
    assert gt_mode([0.4, -0.05, -0.31]) == "0+,2-" and gt_mode([0.1]) == ""
    ds = TrajectoryDataset(tmp_path / "d")
    ds.save_state({"threshold": 0.5})
    rows = [("random", 0, 0.9, (0.4, 0.0)), ("random", 0, 0.1, (0.0, 0.0)), ("grasp", 0, 0.8, (0.0, -0.5)),
            ("gmm", 1, 0.7, (0.35, 0.0)), ("gmm", 1, 0.9, (0.0, 0.45))]
    for i, (s, r, score, delta) in enumerate(rows):
        # the first random draw reached none of its key poses and succeeded anyway; the second reached all
        reached = {0: False, 1: True, 2: True}.get(i)  # (the GMM records predate the field)
        extra = {} if reached is None else {"reached": reached}
        ds.append(_rec(i), {**_info(i, sampler=s, rnd=r, score=score, delta=delta), "reversed": i == 4, **extra})
    st = dataset_stats(ds)
    assert st["by_sampler"]["random"]["attempts"] == 2 and st["by_sampler"]["random"]["filter_pass_rate"] == 0.5
    rnd = st["by_sampler"]["random"]
    assert rnd["all_reached_rate"] == 0.5 and rnd["gt_success_rate_all_reached"] == 0.0
    assert st["by_sampler"]["grasp"]["gt_success_rate_all_reached"] == 1.0
    assert st["by_sampler"]["gmm"]["all_reached_rate"] is None
    obj = st["objects"]["door:0"]
    assert obj["modes_total"] == 4 and obj["all"]["gt_modes"] == ["0+", "1+", "1-"]
    assert obj["first_round"]["attempts_per_gt_success"] == 1.5 and obj["gmm_rounds"]["attempts_per_gt_success"] == 1.0
    assert obj["gmm_reversed"]["attempts"] == 1 and obj["gmm_reversed"]["gt_modes"] == ["1+"]
    # two modes each, 1.5 -> 1.0 attempts per success
    assert obj["gmm_vs_first_round"] == {"modes": [2, 2], "attempts_per_gt_success": [1.5, 1.0], "holds": True,
                                         "vacuous": False}
    assert st["grasp_vs_random"] == {"door": {"grasp": 1.0, "random": 0.5, "grasp_higher": True}}
    from actaim2.collectors.iterative import _gmm_vs_first_round

    none = {"gt_modes_found": 0, "attempts_per_gt_success": None}
    assert _gmm_vs_first_round(none, none) == {"modes": [0, 0], "attempts_per_gt_success": [None, None],
                                               "holds": True, "vacuous": True}
    lost = _gmm_vs_first_round({"gt_modes_found": 3, "attempts_per_gt_success": 2.0},
                               {"gt_modes_found": 2, "attempts_per_gt_success": 1.0})
    assert not lost["holds"] and not lost["vacuous"]
    assert not _gmm_vs_first_round({"gt_modes_found": 1, "attempts_per_gt_success": 4.0}, none)["holds"]


@pytest.mark.slow
def test_collection_killed_midway_resumes_without_loss_or_duplicates(tmp_path):
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "actaim2.cli", "collect", "--objects", "storage_furniture:0", "--out", str(out),
           "--per-object", "100", "--round-size", "3", "--max-rounds", "2", "--threshold", "0",
           "--camera-size", "64", "--cameras", "3", "--points", "2048", "--no-progress", "--json"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    records = out / "records"
    deadline = time.time() + 300
    while time.time() < deadline and (not records.exists() or len(list(records.iterdir())) < 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = TrajectoryDataset(out, create=False)
    n_before = len(before)
    assert 2 <= n_before < 6, "the collection should have been killed midway"
    saved = {i: (before.infos()[k], before.load(i)[keys.ACTION].clone()) for k, i in enumerate(before.ids())}

    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    after = TrajectoryDataset(out, create=False)
    # 2 rounds of 3: every trajectory once, none lost, none written twice
    assert len(after) == 6 and summary["new_trajectories"] == 6 - n_before
    assert [r["round"] for r in after.infos()] == [0, 0, 0, 1, 1, 1]
    for i, (info, action) in saved.items():
        assert after.infos()[int(i)] == info and torch.equal(after.load(i)[keys.ACTION], action)
    # the second round drew from the GMM fitted on the first round's successes
    assert {r["sampler"] for r in after.infos(round=1)} & {"gmm"}
    stats = dataset_stats(out)
    assert stats["n"] == 6 and stats["objects"]["storage_furniture:0"]["rounds"] == 2


@pytest.mark.gpu
@pytest.mark.slow
def test_collection_batches_envs_on_the_gpu_simulation(tmp_path):
    from actaim2.collectors import CollectionConfig, IterativeCollector

    cfg = CollectionConfig(per_object=100, round_size=8, max_rounds=1, num_envs=4, threshold=0.0, camera_size=64,
                           num_cameras=3, num_points=2048)
    summary = IterativeCollector(["storage_furniture:0"], tmp_path / "gpu", cfg, progress=False).run()
    ds = TrajectoryDataset(tmp_path / "gpu", create=False)
    assert summary["objects"]["storage_furniture:0"]["attempts"] == len(ds) >= 8
    assert all(r["round"] == 0 for r in ds.infos())


@pytest.mark.slow
def test_collection_over_torchrl_distributed_collector(tmp_path):
    """Two workers behind DistributedSyncCollector (torch.distributed, launched locally): the same loop."""
    out = tmp_path / "dist"
    objects = ["storage_furniture:0", "faucet:1"]  # a collector (and a process group) per object, one after another
    cmd = [sys.executable, "-m", "actaim2.cli", "collect", "--objects", *objects, "--out", str(out),
           "--per-object", "100", "--round-size", "4", "--max-rounds", "2", "--threshold", "0",
           "--workers", "2", "--backend", "distributed", "--gmm-share", "1.0",
           "--camera-size", "64", "--cameras", "3", "--points", "2048", "--no-progress", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Traceback" not in res.stderr  # the workers are stopped cleanly once the loop has its trajectories
    ds = TrajectoryDataset(out, create=False)
    for obj in objects:
        infos = ds.infos(object=obj)
        assert [r["round"] for r in infos] == [0, 0, 0, 0, 1, 1, 1, 1]
        assert {r["sampler"] for r in infos[:4]} <= {"random", "grasp"}
        # round 1 is all GMM: the refit and the new mix reached the worker processes (a worker takes
        # an update up in the background, so the batch it was already drawing may keep the old mix)
        assert [r["sampler"] for r in infos[-2:]] == ["gmm", "gmm"]
    actions = torch.stack([ds.load(i)[keys.ACTION] for i in ds.ids()])
    assert len({tuple(a.flatten().tolist()) for a in actions}) == len(ds)  # each worker draws its own key poses


def test_part_rule_judges_each_moving_part_against_its_own_largest_change(tmp_path):
    from actaim2.collectors.iterative import CollectionConfig, IterativeCollector, pack_mask

    drawer, door = torch.zeros(2, 4, 4, dtype=torch.bool), torch.zeros(2, 4, 4, dtype=torch.bool)
    drawer[0, 0, :2] = True  # a small drawer: two cells of view 0
    door[1] = True  # a door: all of view 1
    # (mask, score, ground-truth delta): the drawer's moves score a tenth of the door's
    rows = [(drawer, 0.02, (0.45, 0.0)), (drawer, 0.019, (-0.4, 0.0)), (drawer, 0.004, (0.1, 0.0)),
            (door, 0.3, (0.0, 0.5)), (door, 0.25, (0.0, -0.42)), (door, 0.05, (0.0, 0.08)),
            (torch.zeros(2, 4, 4, dtype=torch.bool), 0.0, (0.0, 0.0))]
    cfg = CollectionConfig(min_calibration=4)
    col = IterativeCollector(["cabinet:0"], tmp_path / "d", cfg, progress=False)
    for i, (mask, score, delta) in enumerate(rows):
        col.dataset.append(_rec(i), {**_info(i, obj="cabinet:0", score=score, delta=delta), "change": pack_mask(mask),
                                     "change_depth": -0.01, "change_displacement": score})
    col.calibrate()
    expected = ["0000000", "0000001", "0000003", "0000004"]
    assert [r["id"] for r in col.successes("cabinet:0")] == expected
    # readers of the dataset and a resumed collector see the same verdicts
    ds = TrajectoryDataset(tmp_path / "d", create=False)
    passed = ds.success_test()
    assert [r["id"] for r in ds.infos() if passed(r)] == expected
    assert [r["id"] for r in IterativeCollector(["cabinet:0"], tmp_path / "d", cfg, progress=False)
            .successes("cabinet:0")] == expected
    st = dataset_stats(ds)
    assert st["success_rule"] == "part" and st["filter"]["filter_gt_agreement"] == 1.0
    assert st["part_rule"] == {"ratio": 0.7}
    assert ds.state["parts"]["0000000"] == ds.state["parts"]["0000002"] != ds.state["parts"]["0000003"]
    assert ds.state["parts"]["0000006"] == -1  # nothing changed
    # the threshold rule on the same data, for comparison
    thr = IterativeCollector(["cabinet:0"], tmp_path / "d", CollectionConfig(min_calibration=4, success_rule="threshold"),
                             progress=False)
    thr.calibrate()
    assert TrajectoryDataset(tmp_path / "d", create=False).state["success_rule"] == "threshold"
    assert [r["id"] for r in thr.successes("cabinet:0")] != expected
    with pytest.raises(ValueError, match="success_rule"):
        IterativeCollector(["cabinet:0"], tmp_path / "d", CollectionConfig(success_rule="vibes"), progress=False)


def test_part_rule_judges_each_direction_on_its_own(tmp_path):
    from actaim2.collectors.iterative import CollectionConfig, IterativeCollector, pack_mask

    drawer = torch.zeros(2, 4, 4, dtype=torch.bool)
    drawer[0, 0] = True
    # (score, change_depth, delta): two pulls (towards the cameras), three pushes; a pull changes more of the image
    rows = [(0.2, -0.01, 0.5), (0.09, -0.004, 0.15), (0.1, 0.01, -0.5), (0.095, 0.009, -0.45), (0.04, 0.002, -0.1)]
    col = IterativeCollector(["cabinet:0"], tmp_path / "d", CollectionConfig(min_calibration=4), progress=False)
    for i, (score, depth, delta) in enumerate(rows):
        col.dataset.append(_rec(i), {**_info(i, obj="cabinet:0", score=score, delta=(delta,)),
                                     "change": pack_mask(drawer), "change_depth": depth, "change_displacement": score})
    col.calibrate()
    assert [r["id"][-1] for r in col.successes("cabinet:0")] == ["0", "2", "3"]  # the full pushes pass too


def test_part_rule_compares_how_far_a_part_moved_not_its_embedding_score(tmp_path):
    from actaim2.collectors.iterative import CollectionConfig, IterativeCollector, pack_mask

    drawer = torch.zeros(2, 4, 4, dtype=torch.bool)
    drawer[0, 0] = True
    # (score, change_displacement, delta), all pulls: the score saturates (a fifth of the range scores
    # 0.8 of a full pull), the displacement follows the pull
    rows = [(0.2, 0.3, 0.5), (0.16, 0.1, 0.2), (0.18, 0.25, 0.4), (0.05, 0.02, 0.05)]
    col = IterativeCollector(["cabinet:0"], tmp_path / "d", CollectionConfig(min_calibration=4), progress=False)
    for i, (score, disp, delta) in enumerate(rows):
        col.dataset.append(_rec(i), {**_info(i, obj="cabinet:0", score=score, delta=(delta,)),
                                     "change": pack_mask(drawer), "change_depth": -0.01,
                                     "change_displacement": disp})
    col.calibrate()
    # the score alone would pass the fifth-of-a-range pull ("1") too
    assert [r["id"][-1] for r in col.successes("cabinet:0")] == ["0", "2"]


def test_change_masks_pack_into_a_record_s_info():
    from actaim2.collectors.iterative import pack_mask, unpack_mask

    assert unpack_mask("10:ffc0").tolist() == [True] * 10
    mask = torch.zeros(2, 4, 4, dtype=torch.bool)
    mask[1, 2, :3] = True
    assert unpack_mask(pack_mask(mask)).tolist() == mask.reshape(-1).tolist()


def test_balanced_training_data_weighs_each_visual_mode_of_an_object_alike(tmp_path):
    """Weights from what the filter saw (the part group and the way it moved), not from ground truth:
    three pulls of a drawer, one push of it, one swing of a door."""
    from actaim2.collectors.training_data import mode_selector_data, visual_mode_weights

    ds = TrajectoryDataset(tmp_path / "d", meta={"camera_size": 64})
    rows = [("cabinet:0", 0, -0.01), ("cabinet:0", 0, -0.02), ("cabinet:0", 0, -0.01), ("cabinet:0", 0, 0.01),
            ("cabinet:0", 1, -0.03), ("door:0", 0, -0.02)]
    ids = []
    for i, (obj, _, way) in enumerate(rows):
        rec = TensorDict({keys.OBS_FEATURES: torch.randn(3, 4), keys.TASK_EMBEDDING: torch.randn(3, 5)}, [])
        ids.append(ds.append(rec, {**_info(i, obj=obj, delta=(0.5,)), "change_depth": way}))
    with pytest.raises(ValueError, match="no calibrated success filter"):
        mode_selector_data(ds)
    ds.save_state({"success_rule": "part", "passed": ids, "parts": {r: p for r, (_, p, _) in zip(ids, rows, strict=True)}})
    recs = ds.infos()
    assert visual_mode_weights(ds, recs, min_count=1).tolist() == pytest.approx([1 / 3, 1 / 3, 1 / 3, 1.0, 1.0, 1.0])
    # by default a lone way weighs as one of two (it may be the filter's mistake)
    assert visual_mode_weights(ds, recs).tolist() == pytest.approx([1 / 3, 1 / 3, 1 / 3, 0.5, 0.5, 0.5])
    assert visual_mode_weights(ds, recs, min_count=3).tolist() == pytest.approx([1 / 3] * 6)
    td = mode_selector_data(ds)
    assert td.get(keys.SAMPLE_WEIGHT).tolist() == pytest.approx([1 / 3, 1 / 3, 1 / 3, 0.5, 0.5, 0.5])
    names = ["cabinet:0", "door:0"]  # the samples' object index counts the sorted names
    assert [names[i] for i in td.get((keys.VALIDATION, "object")).tolist()] == [obj for obj, _, _ in rows]
    with pytest.raises(ValueError, match="min_count must be at least 1"):
        visual_mode_weights(ds, recs, min_count=0)
    # the same object judged without parts (a threshold): the way alone splits it
    ds.save_state({"success_rule": "threshold", "threshold": 0.0})
    assert visual_mode_weights(ds, recs, min_count=1).tolist() == pytest.approx([0.25, 0.25, 0.25, 1.0, 0.25, 1.0])
    ds.save_state({"success_rule": "part", "passed": []})
    with pytest.raises(ValueError, match="no trajectory passed the success filter"):
        mode_selector_data(ds)


def test_training_data_can_keep_each_visual_ways_largest_changes(tmp_path):
    """``min_share``: what the filter passed, less the moves that fall short of ``min_share`` of their way's
    largest: the models imitate full moves, not the partial ones the part rule's 0.7 lets through."""
    from actaim2.collectors.training_data import (
        change_shares,
        mode_selector_data,
        successful_records,
    )

    ds = TrajectoryDataset(tmp_path / "d", meta={"camera_size": 64})
    # a door pulled (towards the cameras) three times, by a full, a 0.9 and a 0.75 move; pushed once, a small
    # move that is that way's largest; a drawer pulled once
    rows = [(0, -0.02, 0.2), (0, -0.02, 0.18), (0, -0.02, 0.15), (0, 0.01, 0.05), (1, -0.01, 0.1)]
    ids = []
    for i, (_, way, size) in enumerate(rows):
        rec = TensorDict({keys.OBS_FEATURES: torch.randn(3, 4), keys.TASK_EMBEDDING: torch.randn(3, 5)}, [])
        ids.append(ds.append(rec, {**_info(i, score=size, delta=(0.5,)), "change_depth": way,
                                   "change_displacement": size}))
    ds.save_state({"success_rule": "part", "passed": ids, "parts": dict(zip(ids, [r[0] for r in rows], strict=True))})
    recs = ds.infos()
    assert change_shares(ds, recs).tolist() == pytest.approx([1.0, 0.9, 0.75, 1.0, 1.0])
    assert [r["id"] for r in successful_records(ds, min_share=0.8)] == [ids[0], ids[1], ids[3], ids[4]]
    assert len(successful_records(ds)) == len(successful_records(ds, min_share=0.0)) == 5
    td = mode_selector_data(ds, min_share=0.8)  # the weights count what is kept
    assert td.get(keys.SAMPLE_WEIGHT).tolist() == pytest.approx([0.5, 0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match="min_share is a share"):
        successful_records(ds, min_share=1.5)
    # judged by a threshold: one way per object, its scores compared
    ds.save_state({"success_rule": "threshold", "threshold": 0.0})
    assert change_shares(ds, recs).tolist() == pytest.approx([1.0, 0.9, 0.75, 0.25, 0.5])

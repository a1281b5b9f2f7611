"""The visual success filter: embeddings, thresholds, the part rule, and the scores of real trajectories."""

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.collectors.success import (
    ChangeMask,
    SuccessFilter,
    TaskEmbedder,
    change_groups,
    classification_report,
    partwise_success,
    supervised_threshold,
    unsupervised_threshold,
)
from actaim2.modules.encoders import (
    MultiViewEncoder,
    PixelEncoder,
    VGG19Features,
    make_image_encoder,
)


def cameras(batch, views=2, size=32):
    """Pinhole cameras looking along +z, 5 m apart so that their clouds do not meet."""
    cam2world = torch.eye(4).repeat(batch, views, 1, 1)
    cam2world[..., 0, 3] = 5.0 * torch.arange(views, dtype=torch.float32)
    f, c = float(size), size / 2
    return {keys.INTRINSICS: torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1]]).repeat(batch, views, 1, 1),
            keys.CAM2WORLD: cam2world}


def obs(batch, views=2, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({keys.RGB: torch.randint(0, 255, (batch, views, size, size, 3), generator=g, dtype=torch.uint8),
                       keys.DEPTH: torch.rand(batch, views, size, size, 1, generator=g) + 0.5,
                       **cameras(batch, views, size)}, [batch])


def test_embedding_is_zero_for_an_unchanged_scene_and_grows_with_change():
    o = obs(3)
    changed = o.clone()
    changed[keys.DEPTH][1, :, :8] += 0.2  # a small part moved
    changed[keys.DEPTH][2, :, :24] += 0.2  # a large part moved
    td = TaskEmbedder()(TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: changed}, [3]))
    s = td[keys.SUCCESS_SCORE]
    assert s[0] == 0 and 0 < s[1] < s[2]
    assert td[keys.TASK_EMBEDDING].shape == td[keys.OBS_FEATURES].shape == (3, 2, 1024)


def test_vgg19_has_torchvision_names_and_loads_a_local_state_dict(tmp_path):
    net = VGG19Features(None)
    names = set(net.state_dict())
    assert "features.0.weight" in names and "features.34.weight" in names  # torchvision's layout
    path = tmp_path / "vgg19-test.pth"
    torch.save({k: v for k, v in net.state_dict().items() if k.startswith("features.")}, path)
    loaded = VGG19Features(str(path))
    assert loaded.source.startswith("imagenet:") and torch.equal(loaded.features[0].weight, net.features[0].weight)
    torch.save({"classifier.0.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a VGG-19 state dict"):
        VGG19Features(str(tmp_path / "bad.pth"))
    enc = MultiViewEncoder(net)
    assert enc(obs(1, size=32)[keys.RGB]).shape == (1, 2, 512)
    assert not any(p.requires_grad for p in net.parameters())  # frozen
    with pytest.raises(ValueError, match="unknown image encoder"):
        make_image_encoder("resnet")
    assert isinstance(make_image_encoder("pixels"), PixelEncoder)


def test_unsupervised_threshold_splits_two_populations_without_labels():
    rng = np.random.default_rng(0)
    still = np.concatenate([np.zeros(30), rng.uniform(0.0, 0.02, 30)])
    moved = rng.uniform(0.1, 0.3, 40)
    t = unsupervised_threshold(np.concatenate([still, moved]))
    assert 0.02 < t < 0.1
    f = SuccessFilter(t)
    td = f(TensorDict({keys.SUCCESS_SCORE: torch.tensor([0.0, 0.2])}, [2]))
    assert td[keys.SUCCESS].tolist() == [False, True]
    with pytest.raises(ValueError, match="at least 4 scores"):
        unsupervised_threshold([0.1, 0.2])


def test_supervised_threshold_and_report():
    scores = [0.0, 0.01, 0.05, 0.2, 0.3]
    labels = [False, False, False, True, True]
    t = supervised_threshold(scores, labels)
    rep = classification_report(scores, labels, t)
    assert rep["accuracy"] == 1.0 and rep["balanced_accuracy"] == 1.0 and rep["positives"] == 2 and rep["n"] == 5


def test_change_mask_locates_a_change_and_ignores_pixels_without_depth():
    o = obs(1, views=2, size=32)
    moved = o.clone()
    moved[keys.DEPTH][0, 1, 16:, 16:] -= 0.1  # bottom-right quarter of view 1 came 10 cm closer
    moved[keys.DEPTH][0, 0, :4, :4] = 0.0  # view 0 lost depth there (no reading): not a change
    td = TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: moved}, [1])
    m = ChangeMask(grid=4)(td)[keys.CHANGE_MASK]
    assert m.dtype == torch.bool and m.shape == (1, 2, 4, 4)
    assert not m[0, 0].any() and m[0, 1, 2:, 2:].all() and not m[0, 1, :2].any()
    # which way: the quarter of one of two views came 10 cm closer; the lost reading does not count
    assert ChangeMask(grid=4)(td)[keys.CHANGE_DEPTH].tolist() == pytest.approx([-0.1 / 8])
    away = o.clone()
    away[keys.DEPTH][0, 0, :8] += 0.05
    assert ChangeMask()(TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: away}, [1]))[keys.CHANGE_DEPTH].item() > 0
    assert ChangeMask()(TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: o}, [1]))[keys.CHANGE_DEPTH].item() == 0.0
    recoloured = o.clone()
    recoloured[keys.RGB][0, 0, :16, :16] = 255 - recoloured[keys.RGB][0, 0, :16, :16]  # the top-left quarter
    m = ChangeMask(grid=4)(TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: recoloured}, [1]))[keys.CHANGE_MASK]
    assert m[0, 0, :2, :2].all() and m.sum() == 4
    with pytest.raises(KeyError, match="O_init and O_final"):
        ChangeMask()(TensorDict({keys.OBS_INIT: o}, [1]))
    cropped = o.clone()
    cropped[keys.RGB] = o[keys.RGB][..., :16, :]
    with pytest.raises(ValueError, match="differ in shape"):
        ChangeMask()(TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: cropped}, [1]))


def test_change_mask_ignores_isolated_pixels_of_a_shifted_silhouette():
    """A part touched without moving: a few edge pixels flip between it and the background metres behind."""
    o = obs(1, views=2, size=32)
    flicker = o.clone()
    flicker[keys.DEPTH][0, 0, 5, 9] += 4.0  # one pixel now sees the background
    flicker[keys.DEPTH][0, 1, 10:12, 21] += 4.0  # two pixels along an edge
    td = TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: flicker}, [1])
    out = ChangeMask(grid=4)(td.clone())
    assert not out[keys.CHANGE_MASK].any()
    assert out[keys.CHANGE_DEPTH].item() == 0.0
    every = ChangeMask(grid=4, min_neighbours=1)(td.clone())  # counting every pixel: two changed cells
    assert int(every[keys.CHANGE_MASK].sum()) == 2 and every[keys.CHANGE_DEPTH].item() > 0
    moved = o.clone()
    moved[keys.DEPTH][0, 1, 10:13, 20:22] -= 0.05  # a real move, however thin, is two pixels wide
    assert int(ChangeMask(grid=4)(TensorDict({keys.OBS_INIT: o, keys.OBS_FINAL: moved}, [1]))[keys.CHANGE_MASK].sum()) == 1
    for bad in (0, 10):
        with pytest.raises(ValueError, match="min_neighbours"):
            ChangeMask(min_neighbours=bad)


def _door_depth(angle_deg: float, size: int = 64) -> torch.Tensor:
    """Depth ``[1, 1, size, size, 1]`` of one camera at the origin looking along +z (``cameras``' first): a wall
    at z = 1.5 m and a door 40 cm wide hinged at x = -0.2 m, z = 1 m, swung ``angle_deg`` towards the camera."""
    f, c = float(size), size / 2
    v, u = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    ray = torch.stack([(u - c) / f, (v - c) / f, torch.ones_like(u)], -1)  # z = 1 per unit of depth
    a = math.radians(angle_deg)
    hinge, along = torch.tensor([-0.2, 0.0, 1.0]), torch.tensor([math.cos(a), 0.0, -math.sin(a)])
    normal = torch.tensor([math.sin(a), 0.0, math.cos(a)])
    t = (hinge @ normal) / (ray @ normal)  # depth at which each ray meets the door's plane
    hit = ray * t[..., None]
    w = (hit - hinge) @ along
    on_door = (w >= 0) & (w <= 0.4) & (hit[..., 1].abs() <= 0.3)
    return torch.where(on_door, t, torch.full_like(t, 1.5)).reshape(1, 1, size, size, 1)


def _displacement(cm, depth0, depth1, cams) -> float:
    rgb = torch.zeros(*depth0.shape[:-1], 3, dtype=torch.uint8)
    td = TensorDict({keys.OBS_INIT: {keys.RGB: rgb, keys.DEPTH: depth0, **cams},
                     keys.OBS_FINAL: {keys.RGB: rgb, keys.DEPTH: depth1}}, [1])
    return cm(td)[keys.CHANGE_DISPLACEMENT].item()


def test_change_displacement_follows_a_pull_and_a_swing():
    """In 3D: a drawer front pulled out moves its surface by the pull; a door swung about its hinge moves its
    far edge by about its width times the sine of the angle, so the displacement grows with the angle."""
    cm = ChangeMask()
    cams = cameras(1, views=1, size=64)
    wall = torch.full((1, 1, 64, 64, 1), 1.0)
    wall[..., 16:48, 16:48, :] = 0.8  # the drawer front, 20 cm in front of the wall
    for pull in (0.02, 0.08):
        assert _displacement(cm, wall, wall - pull * (wall < 1.0), cams) == pytest.approx(pull, rel=0.15)
    closed = _door_depth(0.0)
    disp = [_displacement(cm, closed, _door_depth(a), cams) for a in (5, 10, 20, 30)]
    assert disp == sorted(disp) and disp[0] > 0.01
    assert disp[1] / disp[0] == pytest.approx(2.0, rel=0.2) and disp[2] / disp[1] == pytest.approx(2.0, rel=0.2)
    assert disp[3] == pytest.approx(0.4 * math.sin(math.radians(30)), rel=0.2)  # the edge's distance to the old plane
    assert _displacement(cm, closed, closed, cams) == 0.0
    with pytest.raises(KeyError, match="intrinsics"):
        _displacement(cm, closed, closed, {keys.CAM2WORLD: cams[keys.CAM2WORLD]})


def test_change_size_blends_the_score_and_the_displacement():
    from actaim2.collectors.success import change_size

    score, disp = [0.2, 0.16, 0.0], [0.1, 0.04, 0.2]
    blend = change_size(score, disp)
    assert blend == pytest.approx([0.2 ** 0.6 * 0.1 ** 0.4, 0.16 ** 0.6 * 0.04 ** 0.4, 0.0])
    # between the two: the saturated score of the partial move counts for less than alone
    assert 0.04 / 0.1 < blend[1] / blend[0] < 0.16 / 0.2
    assert change_size([0.2], [-0.1]).tolist() == [0.0]  # a negative displacement counts as none
    with pytest.raises(ValueError, match="3 scores but 2 displacements"):
        change_size(score, disp[:2])


def test_change_groups_put_a_part_s_small_and_large_moves_together():
    small = np.zeros(64, bool)
    small[:4] = True
    large = np.zeros(64, bool)
    large[:16] = True  # the same part moved further: a superset of the small move's cells
    other = np.zeros(64, bool)
    other[40:] = True
    g = change_groups(np.stack([small, large, other, small]))
    assert g[0] == g[1] == g[3] != g[2]
    assert change_groups(np.zeros((1, 8), bool)).tolist() == [0]


def test_partwise_success_scales_with_each_part_not_with_the_object():
    rng = np.random.default_rng(0)
    drawer, door = np.zeros(64, bool), np.zeros(64, bool)
    drawer[:3], door[20:60] = True, True
    # fraction of the way to the limit for each trajectory; the drawer's change is 50x smaller than the door's
    frac = rng.uniform(0, 1, 40)
    frac[[0, 20]] = 1.0  # each part reached its limit once
    part = np.arange(40) >= 20
    scores = np.where(part, 0.5, 0.01) * frac
    masks = np.stack([door if p else drawer for p in part])
    pull = np.full(40, -0.01)  # every move towards the cameras
    passed, groups = partwise_success(scores, masks, ratio=0.6, depth_change=pull)
    assert (passed == (frac >= 0.6)).all()
    assert (partwise_success(scores, masks, depth_change=pull)[0] == (frac >= 0.7)).all()  # the default, PART_RATIO
    assert len(set(groups[:20])) == 1 and len(set(groups[20:])) == 1 and groups[0] != groups[20]
    # no change at all, or a score at the noise floor, never passes
    passed, groups = partwise_success([0.0, 1e-7], np.stack([np.zeros(64, bool), drawer]), depth_change=[0.0, -0.01])
    assert not passed.any() and groups.tolist() == [-1, -1]


def test_each_direction_of_a_part_is_judged_against_its_own_largest_move():
    drawer = np.zeros(64, bool)
    drawer[:12] = True
    # pulled out (towards the cameras) a move scores twice what a push in by as much does; fraction of a
    # move to the limit: pulls 1.0, 0.4; pushes 1.0, 0.9, 0.2
    scores = np.array([0.2, 0.09, 0.1, 0.095, 0.04])
    depth = np.array([-0.01, -0.004, 0.01, 0.009, 0.002])
    masks = np.stack([drawer] * 5)
    passed, part = partwise_success(scores, masks, depth_change=depth)
    assert passed.tolist() == [True, False, True, True, False] and len(set(part)) == 1
    with pytest.raises(ValueError, match="depth changes"):
        partwise_success(scores, masks, depth_change=depth[:2])


def test_embedder_needs_the_robot_hidden_observations():
    with pytest.raises(KeyError, match="O_init and O_final"):
        TaskEmbedder()(TensorDict({keys.OBS_INIT: obs(1)}, [1]))


@pytest.mark.slow
def test_recorded_trajectories_with_known_outcomes_are_separated():
    from actaim2.envs import KeyPoseEnv
    from actaim2.envs.scripted import scripted_keyposes

    env = KeyPoseEnv("storage_furniture:0", camera_width=64, camera_height=64)
    try:
        base = env.base_env
        embed = TaskEmbedder()
        scores, labels, masks, depth = [], [], [], []
        for amount, direction in [(0.45, 1), (0.45, -1), (0.1, 1), (0.05, -1)]:
            td = env.reset()
            kp = scripted_keyposes(base.assets[0], base.placements[0], "joint_drawer_1", direction, amount=amount)
            td.set(keys.ACTION, kp.to_action()[None])
            nxt = env.step(td)["next"]
            scores.append(float(embed(nxt.clone())[keys.SUCCESS_SCORE][0]))
            change = ChangeMask()(nxt.clone())
            masks.append(change[keys.CHANGE_MASK][0].numpy())
            depth.append(float(change[keys.CHANGE_DEPTH][0]))
            labels.append(float(nxt[keys.GT_DELTA].abs().max()) >= 0.3)
        td = env.reset()
        td.set(keys.ACTION, torch.tensor([[[0.3, 0.0, 0.9, 1, 0, 0, 0, 1.0]] * 4]))  # a move in free space
        nxt = env.step(td)["next"]
        scores.append(float(embed(nxt.clone())[keys.SUCCESS_SCORE][0]))
        change = ChangeMask()(nxt.clone())
        masks.append(change[keys.CHANGE_MASK][0].numpy())
        depth.append(float(change[keys.CHANGE_DEPTH][0]))
        labels.append(False)
    finally:
        env.close()
    assert labels == [True, True, False, False, False], labels
    assert min(scores[:2]) > max(scores[2:]), scores  # the 45% moves score above the small moves and the no-op
    assert scores[4] < 1e-3  # robot hidden: a trajectory that touches nothing changes nothing
    # the part rule on these five: the drawer's moves are one part, the two 45% moves pass
    assert not masks[4].any() and all(m.any() for m in masks[:4])
    passed, part = partwise_success(scores, np.stack(masks), depth_change=depth)
    assert passed.tolist() == labels, (passed, scores)
    assert len(set(part[:4].tolist())) == 1 and part[4] == -1


@pytest.mark.slow
def test_success_filter_evaluate_reports_both_rules(capsys):
    from actaim2.cli import main

    assert main(["success-filter", "evaluate", "--objects", "storage_furniture:6", "--calibration-objects",
                 "storage_furniture:4", "--trajectories", "6", "--calibration-trajectories", "4", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["n"] == 6 and rep["calibration_n"] == 4 and rep["eval_objects"] == ["storage_furniture:6"]
    for r in (rep, rep["part_rule"], rep["part_rule"]["by_object"]["storage_furniture:6"]):
        assert {"accuracy", "balanced_accuracy", "precision", "recall", "n", "positives"} <= set(r)
        assert 0.0 <= r["accuracy"] <= 1.0
    assert rep["part_rule"]["n"] == 6 and rep["part_rule"]["ratio"] == 0.7
    # the cabinet's two doors open and close; its drawer's bar slips (measured): only what works is scripted
    tried = rep["scripted_interactions"]["storage_furniture:6"]
    assert tried["catalog"] == 6 and 1 <= tried["workable"] < 6, tried


def test_group_shares_and_the_part_rule_agree():
    """:func:`partwise_success` passes what :func:`group_shares` puts at or above its ratio."""
    from actaim2.collectors.success import group_shares

    rng = np.random.default_rng(0)
    sizes, parts, depth = rng.random(40), rng.integers(-1, 3, 40), rng.normal(size=40)
    share = group_shares(sizes, parts, depth)
    assert ((share >= 0) & (share <= 1)).all() and (share[parts < 0] == 0).all()
    for g in range(3):
        for d in (True, False):
            m = (parts == g) & ((depth > 0) == d)
            if m.any():
                assert share[m].max() == 1.0
                assert share[m] == pytest.approx(sizes[m] / sizes[m].max())
    masks = np.zeros((40, 16), bool)  # three parts where the scene changed, and one trajectory that changed nothing
    for i, g in enumerate(parts):
        if g >= 0:
            masks[i, 4 * g:4 * g + 4] = True
    passed, part = partwise_success(sizes, masks, ratio=0.7, depth_change=depth)
    assert (part[parts < 0] == -1).all() and passed.tolist() == (group_shares(sizes, part, depth) >= 0.7).tolist()
    with pytest.raises(ValueError, match="40 sizes but 3 parts"):
        group_shares(sizes, parts[:3])

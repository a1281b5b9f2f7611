"""The RVT-style action predictor on small synthetic scenes."""

import math

import pytest
import torch

from actaim2 import keys
from actaim2.modules.action_predictor import (
    ActionPredictor,
    ActionPredictorConfig,
    condition_input,
    evaluate_action_predictor,
    load_action_predictor,
    pool_embedding,
    synthetic_keypose_data,
    train_action_predictor,
)
from actaim2.objectives import ActionPredictorLoss
from actaim2.objectives.action_predictor import gaussian_heatmaps
from actaim2.training import ResumeRefused, TrainConfig

CFG = dict(image_size=48, patch_size=8, dim=64, view_layers=1, joint_layers=2, cond_layers=1, embedding_dim=16,
           workspace_center=[0.6, 0.0, 0.5], workspace_half_size=0.4)


def test_output_shapes_and_gradients():
    cfg = ActionPredictorConfig(**CFG)
    model = ActionPredictor(cfg)
    data = synthetic_keypose_data(4, config=cfg, scenes=1)
    out = model(data.clone())
    assert out[keys.ACTION_PREDICTOR, "heatmap_logits"].shape == (4, 5, 48, 48)  # full resolution
    assert out[keys.ACTION_PREDICTOR, "rotation_logits"].shape == (4, 3, 72)
    assert out[keys.ACTION_PREDICTOR, "gripper_logits"].shape == (4, 2)
    losses = ActionPredictorLoss(model)(data)
    assert set(losses.keys()) == {"loss_heatmap", "loss_rotation", "loss_gripper"}
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in model.parameters())
    assert model.predict_trajectory(data[:1][keys.ORTHO_VIEWS], data[:1][keys.TASK_EMBEDDING]).shape == (1, 4, 8)


def test_rotation_bins_round_trip():
    from actaim2.collectors import random_unit_quaternions
    from actaim2.envs.keypose import quat_angle

    model = ActionPredictor(ActionPredictorConfig(**CFG))
    q = random_unit_quaternions(100, generator=torch.Generator().manual_seed(1))
    back = model.bins_to_rotation(model.rotation_to_bins(q))
    assert quat_angle(q, back).max() < 3 * (2 * torch.pi / 72)  # within the bins' diagonal


def test_rotation_vocabulary_keeps_decoded_rotations_among_the_training_ones(tmp_path):
    from tensordict import TensorDict

    from actaim2.collectors import random_unit_quaternions
    from actaim2.envs.keypose import quat_angle

    cfg = ActionPredictorConfig(**CFG)
    model = ActionPredictor(cfg)
    held = random_unit_quaternions(2, generator=torch.Generator().manual_seed(3))  # two ways to hold the hand
    a = torch.zeros(6, 3, 8)  # three stages only: the fourth has no vocabulary
    a[:, :, 3:7] = held[torch.arange(6) % 2][:, None]
    data = TensorDict({keys.ACTION: a.reshape(-1, 8), keys.STAGE: torch.arange(3).repeat(6)}, [18])
    assert model.set_rotation_vocabulary(data) == 6  # two distinct rotations per stage
    # logits whose per-axis best bins mix the two rotations: the vocabulary gives one of them whole
    b0, b1 = model.rotation_to_bins(held)
    logits = torch.zeros(1, 3, cfg.rotation_bins)
    logits[0, torch.arange(3), b0] = 2.0
    logits[0, torch.arange(3), b1] = 2.0
    logits[0, 0, b1[0]] = 2.5  # axis 0 prefers the second, axes 1 and 2 tie
    plain = model.bins_to_rotation(logits.argmax(-1))
    assert quat_angle(plain, held[:1]).item() > 0.3 and quat_angle(plain, held[1:]).item() > 0.3
    assert torch.allclose(model.decode_rotation(logits, torch.tensor([1])), held[1:], atol=1e-6)
    assert torch.allclose(model.decode_rotation(logits, torch.tensor([3])), plain)  # a stage it never saw
    # saved and loaded with its size
    path = tmp_path / "ap.pt"
    torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, path)
    assert torch.equal(load_action_predictor(path).rotation_vocabulary, model.rotation_vocabulary)
    assert torch.allclose(load_action_predictor(path).decode_rotation(logits, torch.tensor([1])), held[1:], atol=1e-6)
    with pytest.raises(KeyError, match="action"):
        model.set_rotation_vocabulary(data.exclude(keys.ACTION))


def test_gaussian_targets_peak_at_the_pixel():
    h = gaussian_heatmaps(torch.tensor([[[10.5, 20.5]]]), 32, 1.5)
    assert torch.isclose(h.sum(), torch.tensor(1.0))
    assert divmod(int(h.flatten().argmax()), 32) == (20, 10)


@pytest.mark.slow
def test_overfits_a_small_synthetic_dataset(tmp_path):
    torch.manual_seed(0)
    cfg = ActionPredictorConfig(**CFG)
    data = synthetic_keypose_data(64, config=cfg, scenes=4)
    ckpt = tmp_path / "ap.pt"
    model, history = train_action_predictor(data, config=cfg, checkpoint=ckpt,
                                            train=TrainConfig(steps=500, batch_size=16, lr=5e-4, progress=False,
                                                              log_every=100))
    res = evaluate_action_predictor(model, data)
    # every target within about a view pixel (1.7 cm); the CPU's kernels decide whether 1 of the 64 lands at 1.3 cm
    assert res["within_1cm"] >= 0.95 and res["position_error_max_m"] < 0.02 and res["position_error_mean_m"] < 0.006, res
    assert res["rotation_within_one_bin"] == 1.0 and res["gripper_accuracy"] == 1.0, res
    # two different embeddings on the same observation give two different targets
    scene = data[keys.VALIDATION, "scene"]
    code = data[keys.VALIDATION, "code"]
    a = data[(scene == 0) & (code == 0)][:1]
    b = data[(scene == 0) & (code == 1)][:1]
    pa, pb = model.predict_keypose(a), model.predict_keypose(b)
    assert (a[keys.ACTION][:, :3] - b[keys.ACTION][:, :3]).norm() > 0.03
    assert (pa[:, :3] - a[keys.ACTION][:, :3]).norm() < 0.01 and (pb[:, :3] - b[keys.ACTION][:, :3]).norm() < 0.01
    again = load_action_predictor(ckpt)
    assert torch.allclose(again.predict_keypose(a), pa, atol=1e-5)

    from actaim2.evaluation import heatmap_figure

    path = heatmap_figure(model, a[0][keys.ORTHO_VIEWS], torch.cat([a[keys.TASK_EMBEDDING], b[keys.TASK_EMBEDDING]]),
                          path=tmp_path / "heat.png", stage=int(a[0][keys.STAGE]))
    assert (tmp_path / "heat.png").stat().st_size > 1000 and path.endswith("heat.png")


def test_condition_input_keeps_the_embeddings_direction_and_size_apart():
    e = torch.randn(3, 16)
    big, small = condition_input(e, 2), condition_input(1e-3 * e, 2)
    assert torch.allclose(big[:, :16], small[:, :16], atol=1e-5)  # the direction, part by part
    assert torch.allclose(big[:, 16:] - small[:, 16:], torch.full((3, 2), 3 * math.log(10)), atol=1e-4)
    with pytest.raises(ValueError, match="embedding_views"):
        ActionPredictor(ActionPredictorConfig(**{**CFG, "embedding_views": 3}))


def test_a_pooled_embedding_is_read_cell_by_cell(tmp_path):
    # two cameras' parts, each a pixel encoder's 4 x 8 x 8 grid, read as 2 x 2 cells of 4 x 4 pixels
    cfg = ActionPredictorConfig(**{**CFG, "embedding_dim": 2 * 256, "embedding_views": 2, "embedding_pool": 2})
    model = ActionPredictor(cfg).eval()
    assert model.net.module.cond[0].in_features == 2 * 4 * 2 * 2 + 2  # the cells, then each part's log size
    e = torch.randn(3, 2 * 256)
    cells = pool_embedding(e, 2, (4, 8, 8), 2)
    assert torch.allclose(cells.reshape(3, 2, 4, 2, 2)[:, 1, 3, 0, 1],
                          e.reshape(3, 2, 4, 8, 8)[:, 1, 3, :4, 4:].mean((-1, -2)))
    # pixels moved within their cell do not change what the predictor does; moved to another cell they do
    grid = e.reshape(3, 2, 4, 8, 8)
    within = grid.clone()
    within[..., :4, :4] = grid[..., :4, :4].flip(-1)
    across = grid.roll(4, -1)
    views = torch.rand(3, 5, 10, 48, 48)
    stage = torch.tensor([0, 1, 3])

    def heat(emb):
        return model.net.module(views, emb.reshape(3, -1), stage)[0]

    assert torch.allclose(heat(grid), heat(within), atol=1e-5)
    assert not torch.allclose(heat(grid), heat(across), atol=1e-3)
    ckpt = tmp_path / "pooled.pt"
    torch.save({"model": model.state_dict(), "config": cfg.to_dict()}, ckpt)
    assert load_action_predictor(ckpt).config.embedding_pool == 2
    for bad, match in ((3, "does not divide the embedding's 8 x 8 grid"), (-1, "embedding_pool must be 0"),
                       (True, "embedding_pool must be 0")):
        with pytest.raises(ValueError, match=match):
            ActionPredictor(ActionPredictorConfig(**{**cfg.to_dict(), "views": cfg.views, "embedding_pool": bad}))
    with pytest.raises(ValueError, match="needs each embedding part to be a pixel encoder's grid"):
        ActionPredictor(ActionPredictorConfig(**{**CFG, "embedding_dim": 20, "embedding_pool": 2}))  # no 4 x s x s


@pytest.mark.slow
def test_a_scene_with_thirty_times_smaller_embeddings_is_learnt_as_well():
    # a faucet's two ways differ by about a thirtieth of a cabinet's
    torch.manual_seed(0)
    cfg = ActionPredictorConfig(**CFG, embedding_views=2)
    data = synthetic_keypose_data(64, config=cfg, scenes=2)
    scene = data[keys.VALIDATION, "scene"]
    eps = data[keys.TASK_EMBEDDING].clone()
    eps[scene == 1] *= 0.03
    data[keys.TASK_EMBEDDING] = eps
    model, _ = train_action_predictor(data, config=cfg, train=TrainConfig(steps=500, batch_size=16, lr=5e-4,
                                                                          progress=False))
    for res in [evaluate_action_predictor(model, data[scene == s]) for s in (0, 1)]:
        assert res["within_1cm"] == 1.0 and res["rotation_within_one_bin"] == 1.0, res
        assert res["gripper_accuracy"] == 1.0, res


def test_cli_train_action_predictor_and_bad_dataset(tmp_path, capsys):
    import json

    from actaim2.cli import main

    cfg = ActionPredictorConfig(**CFG)
    synthetic_keypose_data(8, config=cfg, scenes=1).memmap(tmp_path / "d")
    ckpt = tmp_path / "ap.pt"
    assert main(["train", "action-predictor", "--dataset", str(tmp_path / "d"), "--out", str(ckpt), "--steps", "3",
                 "--workspace", "0.6", "0", "0.5", "0.4"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["final"]["step"] == 3
    assert load_action_predictor(ckpt).config.image_size == 48
    shifted = tmp_path / "ap_shift.pt"
    assert main(["train", "action-predictor", "--dataset", str(tmp_path / "d"), "--out", str(shifted), "--steps", "2",
                 "--workspace", "0.6", "0", "0.5", "0.4", "--shift", "2"]) == 0
    assert torch.load(shifted, weights_only=False)["loss_config"] == {"shift": 2}
    pooled = tmp_path / "ap_pool.pt"  # the synthetic 16-feature embedding is a 4 x 2 x 2 grid
    assert main(["train", "action-predictor", "--dataset", str(tmp_path / "d"), "--out", str(pooled), "--steps", "2",
                 "--workspace", "0.6", "0", "0.5", "0.4", "--embedding-pool", "1"]) == 0
    assert load_action_predictor(pooled).config.embedding_pool == 1
    with pytest.raises(SystemExit):
        main(["train", "action-predictor", "--dataset", str(tmp_path / "d"), "--out", str(shifted), "--shift", "-2"])
    assert "--shift: must be 0 or more voxels" in capsys.readouterr().err
    synthetic_keypose_data(4, config=cfg, scenes=1).exclude(keys.ACTION).memmap(tmp_path / "bad")
    with pytest.raises(SystemExit, match="has no \\['action'\\]"):
        main(["train", "action-predictor", "--dataset", str(tmp_path / "bad"), "--out", str(ckpt)])


def test_training_with_shift_moves_minibatches_not_the_dataset(tmp_path, monkeypatch):
    cfg = ActionPredictorConfig(**CFG)
    data = synthetic_keypose_data(16, config=cfg, scenes=2)
    before = data.clone()
    seen = []
    original = ActionPredictorLoss.forward

    def spy(self, td):
        seen.append(td.get(keys.ACTION)[:, :3].clone())
        return original(self, td)

    monkeypatch.setattr(ActionPredictorLoss, "forward", spy)
    _, history = train_action_predictor(data, config=cfg, shift=2, checkpoint=tmp_path / "ap.pt",
                                        train=TrainConfig(steps=6, batch_size=16, progress=False, log_every=3))
    assert (data == before).all() and len(history) == 2
    targets = before.get(keys.ACTION)[:, :3]
    px = cfg.ortho_views().pixel_size
    for t in seen:  # every minibatch's key poses sit whole voxels, at most 2 each way, from one of the data's
        d = (t[:, None] - targets[None]) / px
        close = ((d - d.round()).abs() < 1e-3).all(-1) & (d.round().abs() <= 2).all(-1)
        assert close.any(1).all()
    assert any(not torch.isin(t[:, 0], targets[:, 0]).all() for t in seen)  # and some have moved


def test_a_resumed_shifted_training_ends_where_an_uninterrupted_one_does(tmp_path):
    """The checkpoint holds the minibatch draws' and RandomViewShift's generators: three steps, a stop and three
    more give the same model as six steps at once."""
    torch.manual_seed(0)
    cfg = ActionPredictorConfig(**CFG)
    data = synthetic_keypose_data(16, config=cfg, scenes=2)

    def train(steps, path, shift=2):
        torch.manual_seed(1)  # the same initial weights
        return train_action_predictor(data, config=cfg, shift=shift, checkpoint=path,
                                      train=TrainConfig(steps=steps, batch_size=4, progress=False,
                                                        checkpoint_every=100))[0]

    whole = train(6, tmp_path / "whole.pt")
    train(3, tmp_path / "parts.pt")
    resumed = train(6, tmp_path / "parts.pt")
    a, b = whole.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    saved = torch.load(tmp_path / "parts.pt", weights_only=False)
    assert saved["step"] == 6 and {"generator", "transform"} <= saved.keys()
    with pytest.raises(ResumeRefused, match=r"another loss config \(shift=2, not 3\)"):  # resumed under another shift
        train(8, tmp_path / "parts.pt", shift=3)


def test_training_follows_its_seed_whatever_the_global_generator_holds():
    cfg = ActionPredictorConfig(**CFG)
    data = synthetic_keypose_data(8, config=cfg, scenes=1)

    def trained(seed, global_seed):
        torch.manual_seed(global_seed)  # what ran before in the process
        model, _ = train_action_predictor(data, config=cfg, train=TrainConfig(steps=3, batch_size=4, seed=seed,
                                                                               progress=False))
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    assert torch.equal(trained(0, 1), trained(0, 2))
    assert not torch.equal(trained(0, 1), trained(1, 1))

"""Training the action predictor on small synthetic scenes: it overfits them, shifts minibatches, resumes, follows its seed."""

import pytest
import torch
from conftest import SMALL_ACTION_PREDICTOR as CFG

from actaim2 import keys
from actaim2.modules.action_predictor import ActionPredictorConfig, synthetic_keypose_data
from actaim2.objectives import ActionPredictorLoss
from actaim2.trainers import (
    ResumeRefused,
    TrainConfig,
    evaluate_action_predictor,
    load_action_predictor,
    train_action_predictor,
)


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

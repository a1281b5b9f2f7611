"""The RVT-style action predictor on small synthetic scenes."""

import math

import pytest
import torch
from conftest import SMALL_ACTION_PREDICTOR as CFG

from actaim2 import keys
from actaim2.modules.action_predictor import (
    ActionPredictor,
    ActionPredictorConfig,
    condition_input,
    pool_embedding,
    synthetic_keypose_data,
)
from actaim2.objectives import ActionPredictorLoss
from actaim2.objectives.action_predictor import gaussian_heatmaps
from actaim2.trainers import load_action_predictor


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
    from actaim2.envs.keypose import quat_angle, random_unit_quaternions

    model = ActionPredictor(ActionPredictorConfig(**CFG))
    q = random_unit_quaternions(100, generator=torch.Generator().manual_seed(1))
    back = model.bins_to_rotation(model.rotation_to_bins(q))
    assert quat_angle(q, back).max() < 3 * (2 * torch.pi / 72)  # within the bins' diagonal


def test_rotation_vocabulary_keeps_decoded_rotations_among_the_training_ones(tmp_path):
    from tensordict import TensorDict

    from actaim2.envs.keypose import quat_angle, random_unit_quaternions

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

"""The losses as torchrl LossModules: configurable keys (set_keys), in_keys / out_keys, the loss-owned
Gumbel-softmax temperature schedule."""

import math

import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.modules import vqvae
from actaim2.modules.action_predictor import (
    ActionPredictor,
    ActionPredictorConfig,
    synthetic_keypose_data,
)
from actaim2.modules.mode_selector import ModeSelector, ModeSelectorConfig, synthetic_modes
from actaim2.objectives import ActionPredictorLoss, ModeSelectorLoss, VQVAELoss
from actaim2.trainers import TrainConfig, fit

SMALL = dict(num_views=3, obs_dim=8, embedding_dim=8, hidden=32, x_dim=4, y_dim=4, decoder_layers=1)
AP_CFG = dict(image_size=32, patch_size=8, dim=32, view_layers=1, joint_layers=1, cond_layers=1, embedding_dim=16,
              workspace_center=[0.6, 0.0, 0.5], workspace_half_size=0.4)
MS_LOSSES = ["loss_reconstruction", "loss_kl_x", "loss_kl_y", "loss_kl_c", "loss_cluster_balance", "loss_coverage"]


def _ms_data(n: int = 12) -> TensorDict:
    """Mode-selector samples where the first observation is seen three times with different embeddings,
    so that the coverage term is not zero."""
    data = synthetic_modes(n, num_views=3, obs_dim=8, embedding_dim=8)
    obs = data.get(keys.OBS_FEATURES).clone()
    obs[1:3] = obs[0]
    data.set(keys.OBS_FEATURES, obs)
    return data


def _ms_loss(**kw) -> ModeSelectorLoss:
    torch.manual_seed(0)
    model = ModeSelector(ModeSelectorConfig(**SMALL))
    model.set_statistics(_ms_data(64))
    return ModeSelectorLoss(model, **kw)


def _under(data: TensorDict, moves: dict) -> TensorDict:
    """``data`` with each entry ``old`` found only under ``new`` (``moves``: {old: new})."""
    out = data.clone(False)
    for old, new in moves.items():
        out.set(new, out.get(old))
        out.del_(old)
    return out


# --- ModeSelectorLoss: keys ----------------------------------------------------------------------

def test_mode_selector_loss_reads_the_task_embedding_under_the_key_set():
    data = _ms_data()
    loss = _ms_loss()
    torch.manual_seed(1)
    default = loss(data)
    assert float(default["loss_coverage"]) > 0  # the data exercise every term
    custom = _ms_loss()
    custom.set_keys(task_embedding=("custom", "z"))
    moved = _under(data, {keys.TASK_EMBEDDING: ("custom", "z")})
    assert keys.TASK_EMBEDDING not in moved.keys()
    torch.manual_seed(1)
    out = custom(moved)
    assert set(out.keys()) == set(default.keys())
    for k in default.keys():
        assert torch.equal(out[k], default[k]), k
    with pytest.raises(KeyError, match=r"custom"):  # the default key is not read any more
        custom(data)


def test_mode_selector_loss_in_and_out_keys_follow_set_keys():
    loss = _ms_loss()
    assert loss.in_keys == [keys.OBS_FEATURES, keys.TASK_EMBEDDING]
    assert loss.out_keys == [*MS_LOSSES, "temperature", "cluster_entropy"]
    loss.set_keys(obs_features=("obs", "f"), task_embedding=("custom", "z"))
    assert loss.tensor_keys.task_embedding == ("custom", "z")
    assert loss.in_keys == [("obs", "f"), ("custom", "z")]
    loss.set_keys(obs_features=None)  # None: back to the default
    assert loss.in_keys == [keys.OBS_FEATURES, ("custom", "z")]
    out = loss(_under(_ms_data(), {keys.TASK_EMBEDDING: ("custom", "z")}))
    assert list(out.keys()) == loss.out_keys
    assert not any(keys.is_validation_key(k) for k in loss.in_keys)


def test_mode_selector_loss_refuses_an_unknown_key_name():
    with pytest.raises(ValueError, match="embedding is not an accepted tensordict key"):
        _ms_loss().set_keys(embedding="z")


def test_mode_selector_loss_diagnostics_are_not_losses_and_out_keys_can_be_selected():
    loss = _ms_loss()
    out = loss(_ms_data())
    assert [k for k in out.keys() if not k.startswith("loss_")] == ["temperature", "cluster_entropy"]
    assert not out["temperature"].requires_grad and not out["cluster_entropy"].requires_grad
    loss.select_out_keys("loss_reconstruction", "temperature")  # torchrl's selection works on it
    assert set(loss(_ms_data()).keys()) == {"loss_reconstruction", "temperature"}


# --- ModeSelectorLoss: the temperature schedule ----------------------------------------------------

def test_the_temperature_anneals_over_training_forwards_without_a_call():
    loss = _ms_loss(temperature=1.0, min_temperature=0.5, anneal_rate=0.2, coverage_weight=0.0)
    data = _ms_data()
    seen = [float(loss(data)["temperature"]) for _ in range(6)]
    assert seen == pytest.approx([1.0, *(max(0.5, math.exp(-0.2 * i)) for i in range(1, 6))])
    assert seen[1] < seen[0] and seen[-1] == 0.5  # down to the floor
    assert int(loss.anneal_step) == 6 and float(loss.temperature) == 0.5


def test_the_temperature_stays_in_eval_mode_without_gradients_and_in_the_warm_up():
    loss = _ms_loss(anneal_rate=0.2, coverage_weight=0.0)
    data = _ms_data()
    loss(data)
    tau = float(loss.temperature)
    loss.eval()
    for _ in range(3):
        assert float(loss(data)["temperature"]) == tau
    loss.train()
    with torch.no_grad():
        loss(data)
    loss.warmup = True
    loss(data)
    assert int(loss.anneal_step) == 1 and float(loss.temperature) == tau
    loss.warmup = False
    assert float(loss(data)["temperature"]) == tau  # the next training forward uses it, then moves on
    assert int(loss.anneal_step) == 2


def test_the_schedule_survives_a_state_dict_round_trip():
    loss = _ms_loss(anneal_rate=0.2, coverage_weight=0.0)
    data = _ms_data()
    for _ in range(4):
        loss(data)
    state = loss.state_dict()
    assert {"anneal_step", "temperature"} <= set(state)
    resumed = _ms_loss(anneal_rate=0.2, coverage_weight=0.0)
    assert int(resumed.anneal_step) == 0
    resumed.load_state_dict(state)
    assert int(resumed.anneal_step) == 4
    assert float(resumed(data)["temperature"]) == float(loss(data)["temperature"]) == pytest.approx(
        loss.temperature_at(4))
    assert int(resumed.anneal_step) == int(loss.anneal_step) == 5


def test_set_step_moves_the_schedule_by_hand():
    loss = _ms_loss(anneal_rate=0.2, coverage_weight=0.0)
    assert loss.set_step(3) == pytest.approx(loss.temperature_at(3))
    assert int(loss.anneal_step) == 3
    assert float(loss(_ms_data())["temperature"]) == pytest.approx(loss.temperature_at(3))


def _fit(loss: ModeSelectorLoss, steps: int, checkpoint=None) -> list[dict]:
    return fit(loss.model, loss, _ms_data(32), checkpoint=checkpoint,
               config=TrainConfig(steps=steps, batch_size=8, log_every=1, progress=False, device="cpu"))


def test_fit_sums_only_the_loss_terms_and_the_schedule_moves_once_a_step():
    loss = _ms_loss(anneal_rate=0.2, coverage_weight=0.0)
    history = _fit(loss, 3)
    assert int(loss.anneal_step) == 3
    for i, row in enumerate(history):
        assert row["loss"] == pytest.approx(sum(v for k, v in row.items() if k.startswith("loss_")), rel=1e-5)
        assert row["temperature"] == pytest.approx(loss.temperature_at(i))


def test_a_resumed_fit_continues_the_schedule(tmp_path):
    ckpt = tmp_path / "ms.pt"
    _fit(_ms_loss(anneal_rate=0.2, coverage_weight=0.0), 2, ckpt)
    resumed = _ms_loss(anneal_rate=0.2, coverage_weight=0.0)
    history = _fit(resumed, 4, ckpt)
    assert [row["temperature"] for row in history[-2:]] == pytest.approx([resumed.temperature_at(i) for i in (2, 3)])
    assert int(resumed.anneal_step) == 4


# --- ActionPredictorLoss -----------------------------------------------------------------------------

def _ap():
    cfg = ActionPredictorConfig(**AP_CFG)
    torch.manual_seed(0)
    return ActionPredictor(cfg), synthetic_keypose_data(4, config=cfg, scenes=1)


def test_action_predictor_loss_reads_every_entry_under_the_key_set():
    model, data = _ap()
    default = ActionPredictorLoss(model)(data)
    moves = {keys.ORTHO_VIEWS: ("obs", "views"), keys.TASK_EMBEDDING: ("custom", "z"), keys.STAGE: ("obs", "stage"),
             keys.ACTION: ("expert", "keypose")}
    loss = ActionPredictorLoss(model)
    loss.set_keys(ortho_views=("obs", "views"), task_embedding=("custom", "z"), stage=("obs", "stage"),
                  action=("expert", "keypose"))
    assert loss.in_keys == list(moves.values())
    out = loss(_under(data, moves))
    for k in default.keys():
        assert torch.equal(out[k], default[k]), k
    with pytest.raises(KeyError, match="expert"):
        loss(data)


def test_action_predictor_loss_keys_and_unknown_names():
    model, _ = _ap()
    loss = ActionPredictorLoss(model)
    assert loss.in_keys == [keys.ORTHO_VIEWS, keys.TASK_EMBEDDING, keys.STAGE, keys.ACTION]
    assert loss.out_keys == ["loss_heatmap", "loss_rotation", "loss_gripper"]
    loss.set_keys(action=("expert", "keypose"))
    assert loss.in_keys[-1] == ("expert", "keypose")
    loss.set_keys(action=None)
    assert loss.in_keys[-1] == keys.ACTION
    with pytest.raises(ValueError, match="keypose is not an accepted tensordict key"):
        loss.set_keys(keypose="action")


# --- VQVAELoss -----------------------------------------------------------------------------------------

def test_vqvae_loss_reads_the_key_set():
    torch.manual_seed(0)
    model = vqvae.VQVAEModeSelector(vqvae.VQVAEConfig(num_views=3, obs_dim=8, embedding_dim=8, hidden=32))
    data = _ms_data()
    model.direction.set_statistics(data.get(keys.TASK_EMBEDDING))
    loss = VQVAELoss(model)
    assert loss.in_keys == [keys.OBS_FEATURES, keys.TASK_EMBEDDING]
    default = loss(data)
    assert list(default.keys()) == loss.out_keys == ["loss_reconstruction", "loss_codebook", "loss_commitment"]
    loss.set_keys(task_embedding=("custom", "z"))
    assert loss.in_keys == [keys.OBS_FEATURES, ("custom", "z")]
    out = loss(_under(data, {keys.TASK_EMBEDDING: ("custom", "z")}))
    assert all(torch.equal(out[k], default[k]) for k in default.keys())
    with pytest.raises(ValueError, match="z is not an accepted tensordict key"):
        loss.set_keys(z="z")

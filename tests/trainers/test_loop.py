"""The shared training loop: minibatches drawn uniformly, or by each sample's weight."""

import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.trainers import TrainConfig, fit


class _Seen(torch.nn.Module):
    """A one-parameter loss that records which samples each minibatch held."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.seen: list[int] = []

    def forward(self, batch):
        self.seen += batch.get("i").tolist()
        return TensorDict({"loss_x": (self.w - batch.get("i").float()).pow(2).mean()}, [])


def _data(weights=None):
    td = TensorDict({"i": torch.arange(4)}, [4])
    if weights is not None:
        td.set(keys.SAMPLE_WEIGHT, torch.tensor(weights, dtype=torch.float32))
    return td


def test_fit_draws_minibatches_by_sample_weight():
    cfg = TrainConfig(steps=50, batch_size=4, seed=0, progress=False, device="cpu")
    uniform = _Seen()
    fit(uniform, uniform, _data(), config=cfg)
    assert set(uniform.seen) == {0, 1, 2, 3}
    weighted = _Seen()
    fit(weighted, weighted, _data([0.0, 1.0, 0.0, 3.0]), config=cfg)
    counts = torch.bincount(torch.tensor(weighted.seen), minlength=4)
    assert counts[0] == counts[2] == 0 and counts.sum() == 200
    assert 2.0 < counts[3] / counts[1] < 4.5  # 3 to 1, from 200 draws
    for bad in ([0.0, 0.0, 0.0, 0.0], [1.0, -1.0, 1.0, 1.0], [1.0, float("nan"), 1.0, 1.0]):
        m = _Seen()
        with pytest.raises(ValueError, match="sample_weight"):
            fit(m, m, _data(bad), config=cfg)


def test_fit_applies_the_transform_to_every_minibatch_before_the_loss():
    class _Double:
        def __init__(self):
            self.calls = 0

        def __call__(self, batch):
            self.calls += 1
            batch.set("i", batch.get("i") + 10)
            return batch

    cfg = TrainConfig(steps=7, batch_size=4, seed=0, progress=False, device="cpu")
    m, t = _Seen(), _Double()
    fit(m, m, _data(), config=cfg, transform=t)
    assert t.calls == 7 and len(m.seen) == 28 and set(m.seen) <= {10, 11, 12, 13}


def test_fit_refuses_to_resume_under_other_loss_options_and_names_them(tmp_path):
    cfg = TrainConfig(steps=3, batch_size=4, seed=0, progress=False, device="cpu")
    ckpt = tmp_path / "run.pt"
    m = _Seen()
    fit(m, m, _data(), config=cfg, checkpoint=ckpt, loss_config={"sigma": 1.5, "shift": 0})
    assert torch.load(ckpt, weights_only=False)["loss_config"] == {"sigma": 1.5, "shift": 0}
    longer = TrainConfig(steps=5, batch_size=4, seed=0, progress=False, device="cpu")
    with pytest.raises(ValueError, match=r"run.pt: the checkpoint was trained with another loss config "
                                         r"\(shift=0, not 2\)"):
        fit(_Seen(), _Seen(), _data(), config=longer, checkpoint=ckpt, loss_config={"sigma": 1.5, "shift": 2})
    with pytest.raises(ValueError, match=r"another loss config \(scale=unset, not 0.1\)"):  # a field only one holds
        fit(_Seen(), _Seen(), _data(), config=longer, checkpoint=ckpt, loss_config={"sigma": 1.5, "shift": 0,
                                                                                   "scale": 0.1})
    resumed = _Seen()  # under the same options the run goes on from step 3
    fit(resumed, resumed, _data(), config=longer, checkpoint=ckpt, loss_config={"sigma": 1.5, "shift": 0})
    assert len(resumed.seen) == 8 and torch.load(ckpt, weights_only=False)["step"] == 5


class _Regress(torch.nn.Module):
    """A linear least-squares loss on fixed data: its weights move every step."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(3)
        self.lin = torch.nn.Linear(3, 1)

    def forward(self, batch):
        return TensorDict({"loss_mse": (self.lin(batch.get("x")) - batch.get("y")).pow(2).mean()}, [])


def _regression_data():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(32, 3, generator=g)
    return TensorDict({"x": x, "y": x @ torch.tensor([[1.0], [-2.0], [0.5]])}, [32])


def test_a_training_cut_off_resumes_to_the_uninterrupted_model(tmp_path):
    """The checkpoint holds the weights, the optimiser and the minibatch draws: a run killed at step 4 and
    resumed ends with the same weights as one never stopped."""
    cfg = TrainConfig(steps=6, batch_size=8, lr=0.05, seed=0, progress=False, device="cpu", checkpoint_every=2)
    whole = _Regress()
    fit(whole, whole, _regression_data(), config=cfg, checkpoint=tmp_path / "whole.pt")

    def crash(step):
        if step == 4:
            raise KeyboardInterrupt

    cut = _Regress()
    with pytest.raises(KeyboardInterrupt):
        fit(cut, cut, _regression_data(), config=cfg, checkpoint=tmp_path / "cut.pt", on_step=crash)
    assert torch.load(tmp_path / "cut.pt", weights_only=False)["step"] == 4
    resumed = _Regress()
    fit(resumed, resumed, _regression_data(), config=cfg, checkpoint=tmp_path / "cut.pt")
    a, b = whole.state_dict(), resumed.state_dict()
    assert all(torch.allclose(a[k], b[k], atol=0, rtol=0) for k in a)
    final = torch.load(tmp_path / "cut.pt", weights_only=False)
    assert final["step"] == 6 and all(torch.equal(final["model"][k], a[k]) for k in a)


def test_fit_names_a_file_that_is_not_its_checkpoint(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"model": {}, "step": 3}, path)
    loss = _Seen()
    with pytest.raises(ValueError, match=r"other.pt: not a checkpoint fit\(\) wrote \(no config, loss_config, optim, "
                                         r"history, generator\)"):
        fit(loss, loss, _data(), config=TrainConfig(steps=4, batch_size=2, progress=False, device="cpu"), checkpoint=path)


def test_a_config_with_fields_this_version_lacks_is_refused_by_name():
    from actaim2.modules.action_predictor import ActionPredictorConfig
    from actaim2.modules.mode_selector import ModeSelectorConfig

    saved = {**ModeSelectorConfig().to_dict(), "prior_latent": True, "embedding_norm": "rms"}
    with pytest.raises(ValueError, match=r"a ModeSelectorConfig with fields this actaim2 does not have "
                                         r"\(embedding_norm, prior_latent\): .*train it again"):
        ModeSelectorConfig.from_dict(saved)
    assert ModeSelectorConfig.from_dict(ModeSelectorConfig().to_dict()) == ModeSelectorConfig()
    with pytest.raises(ValueError, match=r"ActionPredictorConfig .*\(embedding_direction\)"):
        ActionPredictorConfig.from_dict({**ActionPredictorConfig().to_dict(), "embedding_direction": True})

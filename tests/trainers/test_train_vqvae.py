"""Training the VQ-VAE mode selector (the baseline): modes separated, the spatial decoder, resumed runs."""

import dataclasses

import pytest
import torch
from conftest import part_scenes

from actaim2 import keys
from actaim2.modules.mode_selector import synthetic_modes
from actaim2.modules.vqvae import VQVAEConfig
from actaim2.objectives import VQVAELoss
from actaim2.trainers import (
    TrainConfig,
    evaluate_vqvae_mode_selector,
    load_vqvae_mode_selector,
    train_vqvae_mode_selector,
)


def test_vqvae_spatial_decoder_trains_resumes_and_is_checked(tmp_path):
    with pytest.raises(ValueError, match="unknown decoder 'transformer'"):
        VQVAEConfig(num_views=1, obs_dim=256, embedding_dim=256, decoder="transformer")
    with pytest.raises(ValueError, match="needs spatial_grid"):
        VQVAEConfig(num_views=1, obs_dim=256, embedding_dim=256, decoder="spatial")
    data = part_scenes(4, 8, seed=0)
    cfg = VQVAEConfig(num_views=1, obs_dim=256, embedding_dim=256, num_clusters=2, hidden=32, decoder="spatial",
                      spatial_grid=(4, 8, 8))
    model, history = train_vqvae_mode_selector(data, config=cfg, checkpoint=tmp_path / "vq.pt",
                                               train=TrainConfig(steps=20, batch_size=16, progress=False))
    assert len(history) and all(torch.isfinite(torch.tensor(h["loss"])) for h in history)
    loaded = load_vqvae_mode_selector(tmp_path / "vq.pt")
    obs = data.get(keys.OBS_FEATURES)[:3]
    assert loaded.config.spatial_grid == (4, 8, 8)
    assert torch.allclose(loaded.generate_all(obs, sample=False), model.generate_all(obs, sample=False))
    report = evaluate_vqvae_mode_selector(model, data)
    assert report["n"] == data.shape[0] and {"clusters_used", "nmi", "ari"} <= set(report)
    with pytest.raises(KeyError, match="needs the validation labels"):
        evaluate_vqvae_mode_selector(model, data.exclude(keys.VALIDATION))


def test_resuming_a_checkpoint_with_another_decoder_names_the_difference(tmp_path):
    data = part_scenes(2, 4, seed=0)
    sizes = dict(num_views=1, obs_dim=256, embedding_dim=256, num_clusters=2, hidden=32)
    quick = TrainConfig(steps=4, batch_size=8, progress=False)
    train_vqvae_mode_selector(data, config=VQVAEConfig(**sizes), train=quick, checkpoint=tmp_path / "vq.pt")
    with pytest.raises(ValueError, match=r"vq.pt: the checkpoint was trained with another model config "
                                         r"\(decoder='mlp', not 'spatial'"):
        train_vqvae_mode_selector(data, config=VQVAEConfig(**sizes, decoder="spatial", spatial_grid=(4, 8, 8)),
                                  train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "vq.pt")


@pytest.mark.parametrize("scale", [1.0, 0.02])
def test_vqvae_mode_selector_separates_synthetic_modes(scale):
    """Also at the scale of real task embeddings (a std of 0.02 a dimension, features of 1)."""
    from sklearn.metrics import normalized_mutual_info_score

    data = synthetic_modes(600, num_modes=3, num_views=2, seed=0)
    data["task_embedding"] = data["task_embedding"] * scale
    V, Do = data["obs_features"].shape[-2:]
    cfg = VQVAEConfig(num_views=V, obs_dim=Do, embedding_dim=data["task_embedding"].shape[-1], num_clusters=3,
                      hidden=64)
    model, hist = train_vqvae_mode_selector(data, config=cfg, train=TrainConfig(steps=600, batch_size=64, lr=2e-3,
                                                                               progress=False))
    nmi = normalized_mutual_info_score(data[keys.VALIDATION, "mode"].numpy(), model.assign(data).numpy())
    assert nmi > 0.7
    assert hist[-1]["loss_reconstruction"] < hist[0]["loss_reconstruction"]
    gen = model.generate_all(data["obs_features"][:4], sample=False)
    assert gen.shape == (4, 3, V, cfg.embedding_dim) and torch.isfinite(gen).all()
    spread = gen.std(1).mean() / data["task_embedding"].std(0).mean()
    assert 0.3 < spread < 3  # the codes decode to distinct embeddings on the data's own scale


@pytest.mark.parametrize("cut", [1, 9], ids=["in the warm-up", "after the codebook"])
def test_a_vqvae_training_cut_off_resumes_to_the_uninterrupted_model(tmp_path, monkeypatch, cut):
    """The checkpoint counts both phases' steps: a run stopped after ``cut`` steps and run again ends with
    the model, and the step count, of one that was never stopped."""
    data = synthetic_modes(64, num_modes=2, num_views=2, seed=0)
    V, Do = data["obs_features"].shape[-2:]
    cfg = VQVAEConfig(num_views=V, obs_dim=Do, embedding_dim=data["task_embedding"].shape[-1], num_clusters=2,
                      hidden=16)
    train = TrainConfig(steps=20, batch_size=8, progress=False, checkpoint_every=1)  # a 2-step warm-up
    whole, _ = train_vqvae_mode_selector(data, config=cfg, train=train, checkpoint=tmp_path / "whole.pt")

    calls, forward = [0], VQVAELoss.forward

    def crash_after_cut(self, td):
        calls[0] += 1
        if calls[0] > cut:
            raise KeyboardInterrupt
        return forward(self, td)

    monkeypatch.setattr(VQVAELoss, "forward", crash_after_cut)
    with pytest.raises(KeyboardInterrupt):
        train_vqvae_mode_selector(data, config=cfg, train=train, checkpoint=tmp_path / "parts.pt")
    assert torch.load(tmp_path / "parts.pt", weights_only=False)["step"] == cut
    monkeypatch.setattr(VQVAELoss, "forward", forward)
    resumed, hist = train_vqvae_mode_selector(data, config=cfg, train=train, checkpoint=tmp_path / "parts.pt")
    a, b = whole.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert torch.load(tmp_path / "parts.pt", weights_only=False)["step"] == 20 and hist[-1]["step"] == 20

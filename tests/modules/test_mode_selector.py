"""The conditional GMVAE mode selector on a synthetic conditional mixture."""

import pytest
import torch
from conftest import SMALL_MODE_SELECTOR as SMALL
from conftest import two_scenes
from tensordict import TensorDict

from actaim2 import keys
from actaim2.modules.mode_selector import ModeSelector, ModeSelectorConfig, synthetic_modes
from actaim2.objectives import ModeSelectorLoss
from actaim2.trainers import load_mode_selector


def test_every_parameter_gets_a_gradient_and_the_terms_are_separate():
    model = ModeSelector(ModeSelectorConfig(**SMALL))
    loss = ModeSelectorLoss(model)
    data = synthetic_modes(64, num_views=3, obs_dim=8, embedding_dim=8)
    out = loss(data)
    assert {"loss_reconstruction", "loss_kl_x", "loss_kl_y", "loss_kl_c", "loss_cluster_balance"} <= set(out.keys())
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    # scale_bias and cluster_offset get gradients through the prior; nothing is left out
    assert not missing, missing


def test_missing_key_is_named():
    loss = ModeSelectorLoss(ModeSelector(ModeSelectorConfig(**SMALL)))
    with pytest.raises(KeyError, match="task_embedding"):
        loss(TensorDict({keys.OBS_FEATURES: torch.randn(2, 3, 8)}, [2]))


def test_generate_shapes():
    model = ModeSelector(ModeSelectorConfig(**SMALL, num_clusters=4))
    obs = torch.randn(5, 3, 8)
    assert model.generate(obs, 2).shape == (5, 3, 8)
    assert model.generate_all(obs, sample=False).shape == (5, 4, 3, 8)


def test_standardise_round_trip_and_statistics_errors():
    model = ModeSelector(ModeSelectorConfig(**SMALL))
    data = two_scenes()
    model.set_statistics(data)
    norm = model.embedding_norm.module
    eps = data.get(keys.TASK_EMBEDDING)
    assert torch.allclose(model.embedding_denorm.module(norm(eps)), eps, rtol=1e-4, atol=1e-5)
    obs = model.obs_norm.module(data.get(keys.OBS_FEATURES))
    assert obs.std(0).mean() == pytest.approx(1.0, rel=1e-4)
    with pytest.raises(KeyError, match="task_embedding"):
        model.set_statistics(data.exclude(keys.TASK_EMBEDDING))
    with pytest.raises(ValueError, match="shape"):
        norm.set_statistics(torch.randn(4, 2, 8))


def test_scenes_group_renders_of_one_observation_and_lone_samples_add_no_coverage():
    loss = ModeSelectorLoss(ModeSelector(ModeSelectorConfig(**SMALL)))
    g = torch.Generator().manual_seed(0)
    a, b = 40.0 * torch.randn(2, 3, 8, generator=g)
    obs = torch.stack([a, a + 1e-3 * torch.randn(3, 8, generator=g), b, a, b + 1e-3, 3.0 * b])
    assert loss.scenes(obs).tolist() == [0, 0, 2, 0, 2, 5]
    # one sample per scene: nothing to cover (it would pull every cluster onto its one embedding)
    lone = TensorDict({keys.OBS_FEATURES: torch.randn(4, 3, 8), keys.TASK_EMBEDDING: torch.randn(4, 3, 8)}, [4])
    assert float(loss(lone)["loss_coverage"]) == 0.0
    assert float(ModeSelectorLoss(loss.model, coverage_weight=0.0)(two_scenes())["loss_coverage"]) == 0.0
    assert float(loss(two_scenes())["loss_coverage"]) > 0.0
    with pytest.raises(ValueError, match="coverage_weight and scene_tolerance must be >= 0"):
        ModeSelectorLoss(loss.model, coverage_weight=-1.0)


def test_direction_standardise_round_trip_in_both_mode_selectors():
    from actaim2.modules.mode_selector import DirectionStandardise

    data = two_scenes(small=0.05)
    eps = data.get(keys.TASK_EMBEDDING)
    norm = DirectionStandardise((3, 8))
    norm.set_statistics(eps)
    v = norm(eps)
    assert v.shape == (eps.shape[0], 3, 9)
    assert torch.allclose(norm.inverse(v), eps, rtol=1e-4, atol=1e-6)
    # a scene 200 times smaller than the other: its directions spread as far as the other's
    small = data.get((keys.VALIDATION, "object")) == 1
    spread = [v[m, :, :8].flatten(1).std(0).mean() for m in (small, ~small)]
    assert 0.5 < float(spread[0] / spread[1]) < 2.0, spread
    model = ModeSelector(ModeSelectorConfig(**SMALL))
    model.set_statistics(data)
    assert model.generate(data.get(keys.OBS_FEATURES)[:4], 1).shape == (4, 3, 8)
    # the VQ-VAE baseline too
    from actaim2.modules.vqvae import VQVAEConfig, VQVAEModeSelector

    vq_cfg = dict(num_views=3, obs_dim=8, embedding_dim=8, num_clusters=2, hidden=16)
    vq = VQVAEModeSelector(VQVAEConfig(**vq_cfg))
    vq.direction.set_statistics(eps)
    assert vq.generate(data.get(keys.OBS_FEATURES)[:4], 1).shape == (4, 3, 8)


# --- the spatial decoder ---------------------------------------------------------------------------------

GRID = dict(num_views=2, obs_dim=4 * 8 * 8, embedding_dim=4 * 8 * 8, hidden=64, x_dim=8, y_dim=8)


def test_spatial_decoder_config_is_checked_and_survives_a_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="unknown decoder 'lstm'"):
        ModeSelectorConfig(**GRID, decoder="lstm")
    with pytest.raises(ValueError, match="needs spatial_grid"):
        ModeSelectorConfig(**GRID, decoder="spatial")
    with pytest.raises(ValueError, match=r"spatial_grid \(4, 8, 4\) must be .* obs_dim \(256\)"):
        ModeSelectorConfig(**GRID, decoder="spatial", spatial_grid=(4, 8, 4))
    cfg = ModeSelectorConfig(**GRID, decoder="spatial", spatial_grid=[4, 8, 8])  # a list, as JSON gives it back
    assert cfg.spatial_grid == (4, 8, 8)
    model = ModeSelector(cfg)
    obs = torch.rand(3, 2, 256)
    assert model.generate_all(obs, sample=False).shape == (3, 8, 2, 256)
    data = TensorDict({keys.OBS_FEATURES: obs, keys.TASK_EMBEDDING: torch.randn(3, 2, 256)}, [3])
    out = ModeSelectorLoss(model)(data)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert not [n for n, p in model.named_parameters() if p.grad is None]
    torch.save({"model": model.state_dict(), "config": cfg.to_dict()}, tmp_path / "ms.pt")
    loaded = load_mode_selector(tmp_path / "ms.pt")
    assert loaded.config.decoder == "spatial"
    y = torch.zeros(3 * 8, cfg.y_dim)
    rep = obs.repeat_interleave(8, 0)
    clusters = torch.arange(8).repeat(3)
    assert torch.allclose(loaded.generate(rep, clusters, y=y, sample=False), model.generate(rep, clusters, y=y, sample=False))


def test_pipeline_gives_both_mode_selectors_one_decoder():
    from actaim2.pipeline import PipelineConfig, mode_selector_configs

    ms, vq = mode_selector_configs(PipelineConfig(), 5, 1024, 1024, grid=(4, 16, 16))
    assert (ms.decoder, vq.decoder, ms.spatial_grid, vq.spatial_grid) == ("transformer", "mlp", None, None)
    ms, vq = mode_selector_configs(PipelineConfig.categories(), 5, 1024, 1024, grid=(4, 16, 16))
    assert (ms.decoder, vq.decoder, ms.spatial_grid, vq.spatial_grid) == ("spatial", "spatial", (4, 16, 16), (4, 16, 16))
    assert (ms.num_clusters, vq.num_clusters) == (8, 8)
    with pytest.raises(ValueError, match="needs features that are an image grid"):
        mode_selector_configs(PipelineConfig.categories(), 5, 512, 512, grid=None)

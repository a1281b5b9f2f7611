"""The conditional GMVAE mode selector on a synthetic conditional mixture."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.modules.mode_selector import (
    ModeSelector,
    ModeSelectorConfig,
    evaluate_mode_selector,
    load_mode_selector,
    synthetic_modes,
    train_mode_selector,
)
from actaim2.objectives import ModeSelectorLoss
from actaim2.training import TrainConfig

SMALL = dict(num_views=3, obs_dim=8, embedding_dim=8, hidden=64, x_dim=8, y_dim=8)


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


@pytest.mark.slow
def test_short_cpu_training_recovers_three_modes(tmp_path):
    torch.manual_seed(0)
    data = synthetic_modes(2500, num_views=3, obs_dim=8, embedding_dim=8, seed=0)
    train, test = data[:2000], data[2000:]
    cfg = ModeSelectorConfig(**SMALL, num_clusters=3)
    ckpt = tmp_path / "ms.pt"
    model, history = train_mode_selector(train, config=cfg, checkpoint=ckpt, log_dir=tmp_path / "logs",
                                         train=TrainConfig(steps=1200, batch_size=128, lr=2e-3, progress=False,
                                                           log_every=100, checkpoint_every=400))
    assert all(torch.isfinite(torch.tensor(h["loss"])) for h in history)
    res = evaluate_mode_selector(model, test)
    assert res["nmi"] >= 0.9, res
    assert (tmp_path / "logs").exists()

    # samples generated from each cluster land on one mode
    g = torch.Generator().manual_seed(0)
    A = torch.randn(3, 8, 8, generator=g) / 8**0.5  # the generator of synthetic_modes(seed=0)
    b = torch.randn(3, 1, 8, generator=g)
    b = 1.5 * b / b.norm(dim=-1, keepdim=True)
    obs = test[keys.OBS_FEATURES][:200]
    means = torch.einsum("nvd,mde->nmve", obs, A) + b[None]  # [n, mode, V, D]
    for c in range(3):
        eps = model.generate(obs, c).detach()
        nearest = ((eps[:, None] - means) ** 2).sum((-1, -2)).argmin(1)
        purity = nearest.bincount(minlength=3).max().item() / len(nearest)
        assert purity >= 0.9, (c, nearest.bincount(minlength=3))

    # the checkpoint rebuilds the same model
    again = load_mode_selector(ckpt)
    assert evaluate_mode_selector(again, test)["nmi"] == pytest.approx(res["nmi"])


@pytest.mark.slow
def test_cli_training_under_torchrun_ddp_and_resume(tmp_path):
    import json
    import os
    import subprocess
    import sys

    data_dir = tmp_path / "data"
    synthetic_modes(400, num_views=3, obs_dim=8, embedding_dim=8).memmap(data_dir)
    ckpt = tmp_path / "ms.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    cmd = [torchrun, "--nproc_per_node", "2", "-m", "actaim2.cli", "train", "mode-selector", "--dataset", str(data_dir),
           "--out", str(ckpt), "--clusters", "3", "--steps", "30", "--device", "cpu", "--batch-size", "32"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert torch.load(ckpt, weights_only=False)["step"] == 30
    # resuming with more steps continues from step 30
    cmd[cmd.index("--steps") + 1] = "40"
    out = subprocess.run([sys.executable] + cmd[3:], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert torch.load(ckpt, weights_only=False)["step"] == 40
    res = subprocess.run([sys.executable, "-m", "actaim2.cli", "evaluate", "mode-selector", "--dataset", str(data_dir),
                          "--checkpoint", str(ckpt), "--json", "--figure-samples", "200"],
                         capture_output=True, text=True, timeout=300)
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert {"nmi", "ari", "reconstruction_mse", "figure"} <= set(report) and os.path.exists(report["figure"])


def _two_scenes(n_per_mode: int = 16, *, small: float = 0.5, large: float = 10.0, seed: int = 0) -> TensorDict:
    """Two scenes, each rendered alike every time (as an object at its reset), with two modes each: one
    scene's changes 20 times smaller than the other's and the features far larger than both (as a
    faucet's next to a cabinet's, from a frozen encoder)."""
    g = torch.Generator().manual_seed(seed)
    scenes = 40.0 * torch.randn(2, 3, 8, generator=g)
    dirs = torch.randn(2, 2, 3, 8, generator=g)
    dirs = dirs / dirs.flatten(2).norm(dim=-1)[..., None, None]
    obs, eps, scene, mode = [], [], [], []
    for s, size in enumerate((large, small)):
        for m in range(2):
            obs.append(scenes[s].expand(n_per_mode, 3, 8))
            eps.append(size * dirs[s, m] + 0.02 * size * torch.randn(n_per_mode, 3, 8, generator=g))
            scene += [s] * n_per_mode
            mode += [m] * n_per_mode
    return TensorDict({keys.OBS_FEATURES: torch.cat(obs), keys.TASK_EMBEDDING: torch.cat(eps),
                       (keys.VALIDATION, "object"): torch.tensor(scene), (keys.VALIDATION, "mode"): torch.tensor(mode)},
                      [4 * n_per_mode])


def test_standardise_round_trip_and_statistics_errors():
    model = ModeSelector(ModeSelectorConfig(**SMALL, embedding_direction=False))
    data = _two_scenes()
    model.set_statistics(data)
    norm = model.embedding_norm.module
    eps = data.get(keys.TASK_EMBEDDING)
    assert torch.allclose(model.embedding_denorm.module(norm(eps)), eps, atol=1e-5)
    assert norm(eps).std(0).mean() == pytest.approx(1.0, rel=1e-4)
    assert model.embedding_std == pytest.approx(float(eps.std(0).mean()), rel=1e-5)
    with pytest.raises(KeyError, match="task_embedding"):
        model.set_statistics(data.exclude(keys.TASK_EMBEDDING))
    with pytest.raises(ValueError, match="shape"):
        norm.set_statistics(torch.randn(4, 2, 8))


def test_checkpoint_without_statistics_is_refused(tmp_path):
    model = ModeSelector(ModeSelectorConfig(**SMALL))
    state = {k: v for k, v in model.state_dict().items() if "norm." not in k}
    torch.save({"model": state, "config": ModeSelectorConfig(**SMALL).to_dict()}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="before input standardisation"):
        load_mode_selector(tmp_path / "old.pt")


@pytest.mark.slow
def test_a_small_scenes_modes_are_reconstructed_and_told_apart():
    # without standardised inputs the small scene's changes drown in the features (relative
    # reconstruction error about 0.8 on a demo faucet, all of its modes in one cluster)
    torch.manual_seed(0)
    data = _two_scenes()
    model, _ = train_mode_selector(data, config=ModeSelectorConfig(**SMALL, num_clusters=4),
                                   train=TrainConfig(steps=400, batch_size=32, lr=1e-3, progress=False))
    with torch.no_grad():
        from tensordict.nn import InteractionType, set_interaction_type

        with set_interaction_type(InteractionType.DETERMINISTIC):
            rec = model.inference(data.select(keys.OBS_FEATURES, keys.TASK_EMBEDDING).clone(False)).get(
                keys.GENERATED_EMBEDDING)
    eps = data.get(keys.TASK_EMBEDDING)
    small = data.get((keys.VALIDATION, "object")) == 1
    rel = (rec - eps).flatten(1).norm(dim=1) / eps.flatten(1).norm(dim=1)
    assert rel[small].median() < 0.35, rel[small].median()
    clusters = model.assign(data)
    mode = data.get((keys.VALIDATION, "mode"))
    for s in (0, 1):
        a = clusters[(data.get((keys.VALIDATION, "object")) == s) & (mode == 0)]
        b = clusters[(data.get((keys.VALIDATION, "object")) == s) & (mode == 1)]
        assert a.mode().values != b.mode().values, (s, a, b)


def test_scenes_group_renders_of_one_observation_and_lone_samples_add_no_coverage():
    loss = ModeSelectorLoss(ModeSelector(ModeSelectorConfig(**SMALL)))
    g = torch.Generator().manual_seed(0)
    a, b = 40.0 * torch.randn(2, 3, 8, generator=g)
    obs = torch.stack([a, a + 1e-3 * torch.randn(3, 8, generator=g), b, a, b + 1e-3, 3.0 * b])
    assert loss.scenes(obs).tolist() == [0, 0, 2, 0, 2, 5]
    # one sample per scene: nothing to cover (it would pull every cluster onto its one embedding)
    lone = TensorDict({keys.OBS_FEATURES: torch.randn(4, 3, 8), keys.TASK_EMBEDDING: torch.randn(4, 3, 8)}, [4])
    assert float(loss(lone)["loss_coverage"]) == 0.0
    assert float(ModeSelectorLoss(loss.model, coverage_weight=0.0)(_two_scenes())["loss_coverage"]) == 0.0
    assert float(loss(_two_scenes())["loss_coverage"]) > 0.0
    with pytest.raises(ValueError, match="coverage"):
        ModeSelectorLoss(loss.model, coverage="everywhere")


@pytest.mark.slow
def test_coverage_makes_every_cluster_generate_one_of_the_scenes_modes():
    # the ELBO alone trains a cluster's prior only where its samples are: for the other scene it
    # generates what the networks extrapolate, and such embeddings executed as failures in the demo
    data = _two_scenes()
    scene, mode = data.get((keys.VALIDATION, "object")), data.get((keys.VALIDATION, "mode"))
    eps = data.get(keys.TASK_EMBEDDING)
    K = 4
    report = {}

    def generated_distances(coverage_weight, direction=True):
        torch.manual_seed(0)
        model, _ = train_mode_selector(data, config=ModeSelectorConfig(**SMALL, num_clusters=K,
                                                                       embedding_direction=direction),
                                       train=TrainConfig(steps=800, batch_size=32, lr=1e-3, progress=False),
                                       coverage_weight=coverage_weight)
        report[coverage_weight] = evaluate_mode_selector(model, data)
        out = []
        for s in (0, 1):  # [K, 2]: each cluster's embedding to the scene's two modes, in the modes' size
            centres = torch.stack([eps[(scene == s) & (mode == m)].mean(0) for m in (0, 1)]).flatten(1)
            first = torch.nonzero(scene == s)[0]
            with torch.no_grad():
                gen = model.generate_all(data.get(keys.OBS_FEATURES)[first], sample=False)[0].flatten(1)
            out.append(torch.cdist(gen, centres) / centres.norm(dim=1).mean())
        return out

    for s, dist in enumerate(generated_distances(1.0)):
        assert (dist.min(1).values < 0.5).all(), (s, dist)
        # balanced: the clusters share the scene's two modes out, two each
        assert dist.argmin(1).bincount(minlength=2).tolist() == [2, 2], (s, dist)
    # without it, some cluster generates an embedding far from both of a scene's modes (with the plain
    # standardisation; seen as directions the extrapolations stay nearer, 0.68 of the modes' size here)
    assert max(float(d.min(1).values.max()) for d in generated_distances(0.0, direction=False)) > 1.0
    # and evaluate_mode_selector tells the two apart with no label
    assert report[1.0]["generation_offset_max"] < 0.5 < 1.0 < report[0.0]["generation_offset_max"], report


def test_direction_standardise_round_trip_and_old_checkpoints_keep_the_plain_standardisation(tmp_path):
    from actaim2.modules.mode_selector import DirectionStandardise

    data = _two_scenes(small=0.05)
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
    # a checkpoint from before the option was trained on the plain standardisation
    old = ModeSelectorConfig(**SMALL, embedding_direction=False).to_dict()
    del old["embedding_direction"]
    plain = ModeSelector(ModeSelectorConfig(**SMALL, embedding_direction=False))
    plain.set_statistics(data)
    torch.save({"model": plain.state_dict(), "config": old}, tmp_path / "old.pt")
    assert load_mode_selector(tmp_path / "old.pt").config.embedding_direction is False
    # the VQ-VAE baseline too
    from actaim2.modules.vqvae import VQVAEConfig, VQVAEModeSelector, load_vqvae_mode_selector

    vq_cfg = dict(num_views=3, obs_dim=8, embedding_dim=8, num_clusters=2, hidden=16)
    vq = VQVAEModeSelector(VQVAEConfig(**vq_cfg))
    vq.set_embedding_statistics(eps)
    assert torch.allclose(vq.unstandardise(vq.standardise(eps)), eps, rtol=1e-4, atol=1e-6)
    assert vq.generate(data.get(keys.OBS_FEATURES)[:4], 1).shape == (4, 3, 8)
    old_vq = VQVAEModeSelector(VQVAEConfig(**vq_cfg, embedding_direction=False))
    saved = VQVAEConfig(**vq_cfg, embedding_direction=False).to_dict()
    del saved["embedding_direction"]
    torch.save({"model": old_vq.state_dict(), "config": saved}, tmp_path / "old_vq.pt")
    assert load_vqvae_mode_selector(tmp_path / "old_vq.pt").config.embedding_direction is False


@pytest.mark.slow
def test_direction_mode_selector_tells_apart_the_modes_of_a_scene_whose_changes_are_tiny():
    # a switch's flips change its embedding about a hundredth as much as a refrigerator's door does
    # (on the six categories' data the plain standardisation generated one flip only; these two small
    # synthetic scenes it still separates): the direction path trains, assigns and generates each mode
    torch.manual_seed(0)
    data = _two_scenes(small=0.05)
    model, _ = train_mode_selector(data, config=ModeSelectorConfig(**SMALL, num_clusters=4, embedding_direction=True),
                                   train=TrainConfig(steps=400, batch_size=32, lr=1e-3, progress=False))
    clusters = model.assign(data)
    scene, mode = data.get((keys.VALIDATION, "object")), data.get((keys.VALIDATION, "mode"))
    for s in (0, 1):
        a, b = clusters[(scene == s) & (mode == 0)], clusters[(scene == s) & (mode == 1)]
        assert a.mode().values != b.mode().values, (s, a, b)
    # and generation: every cluster's embedding for the small scene lies next to one of its modes
    small = scene == 1
    gen = model.generate_all(data.get(keys.OBS_FEATURES)[small][:1], sample=False)[0].flatten(1)
    real = data.get(keys.TASK_EMBEDDING)[small].flatten(1)
    nearest = mode[small][torch.cdist(gen, real).argmin(1)]
    assert set(nearest.tolist()) == {0, 1}, nearest


def _shared_modes(scenes: int = 5, n_per_mode: int = 12, *, seed: int = 0) -> tuple[TensorDict, torch.Tensor]:
    """Scenes whose two modes are the same two changes, give or take a scene's own part: mode 0 moves
    along +u, mode 1 along -u (as opening and closing look alike on two drawers). Returns the data and u."""
    g = torch.Generator().manual_seed(seed)
    obs_all = 40.0 * torch.randn(scenes, 3, 8, generator=g)
    u = torch.randn(3, 8, generator=g)
    u = u / u.norm()
    own = torch.randn(scenes, 3, 8, generator=g)
    own = 0.4 * own / own.flatten(1).norm(dim=-1)[:, None, None]
    obs, eps, scene, mode = [], [], [], []
    for s in range(scenes):
        for m, sign in enumerate((1.0, -1.0)):
            obs.append(obs_all[s].expand(n_per_mode, 3, 8))
            eps.append(sign * u + own[s] + 0.05 * torch.randn(n_per_mode, 3, 8, generator=g))
            scene += [s] * n_per_mode
            mode += [m] * n_per_mode
    td = TensorDict({keys.OBS_FEATURES: torch.cat(obs), keys.TASK_EMBEDDING: torch.cat(eps),
                     (keys.VALIDATION, "object"): torch.tensor(scene), (keys.VALIDATION, "mode"): torch.tensor(mode)},
                    [2 * scenes * n_per_mode])
    return td, u


def test_coverage_anchor_and_obs_noise_are_checked_and_change_only_their_terms():
    data = _two_scenes()
    model = ModeSelector(ModeSelectorConfig(**SMALL))
    model.set_statistics(data)
    with pytest.raises(ValueError, match="coverage_anchor"):
        ModeSelectorLoss(model, coverage_anchor="everyone")
    with pytest.raises(ValueError, match="balanced"):
        ModeSelectorLoss(model, coverage="nearest", coverage_anchor="global")
    with pytest.raises(ValueError, match="obs_noise"):
        ModeSelectorLoss(model, obs_noise=-1.0)
    # the anchors are the prior without its networks: with their last layers zeroed, the prior itself
    torch.nn.init.zeros_(model.prior.module.mean.out[-1].weight)
    torch.nn.init.zeros_(model.prior.module.mean.out[-1].bias)
    torch.nn.init.zeros_(model.prior.module.scale.out[-1].weight)
    torch.nn.init.zeros_(model.prior.module.scale.out[-1].bias)
    loc, scale = model.cluster_anchors()
    assert loc.shape == scale.shape == (8, 3, SMALL["x_dim"])
    out = {}
    for anchor in ("scene", "global"):
        torch.manual_seed(0)
        out[anchor] = ModeSelectorLoss(model, coverage_anchor=anchor)(data)
    # the same prior: the same match, the same loss
    assert torch.allclose(out["scene"]["loss_coverage"], out["global"]["loss_coverage"])
    # once the prior depends on O, the anchors decide the match and the scene's own prior does not
    torch.nn.init.normal_(model.prior.module.mean.out[-1].weight, std=1.0)
    for anchor in ("scene", "global"):
        torch.manual_seed(0)
        out[anchor] = ModeSelectorLoss(model, coverage_anchor=anchor)(data)
    torch.manual_seed(0)
    out["both"] = ModeSelectorLoss(model, coverage_anchor="both")(data)
    assert not torch.allclose(out["scene"]["loss_coverage"], out["global"]["loss_coverage"])
    for k in ("loss_reconstruction", "loss_kl_x", "loss_kl_y"):
        assert torch.allclose(out["scene"][k], out["global"][k]), k
        assert torch.allclose(out["scene"][k], out["both"][k]), k
    # the noise leaves the scenes as they were: the coverage term still sees both of them
    torch.manual_seed(0)
    noisy = ModeSelectorLoss(model, obs_noise=1.0)(data)
    assert float(noisy["loss_coverage"]) > 0.0
    assert not torch.allclose(noisy["loss_reconstruction"], out["scene"]["loss_reconstruction"])


@pytest.mark.slow
def test_global_anchor_gives_a_cluster_one_meaning_on_every_scene_and_a_new_one():
    # (on data this clean the scene's own prior keeps one order too: this checks that the global anchors
    # keep it, up to a scene never seen; the fast test above checks that they decide the match)
    data, u = _shared_modes(scenes=5)
    scene = data.get((keys.VALIDATION, "object"))
    train, new = data[scene < 4], data[scene == 4]
    torch.manual_seed(0)
    model, _ = train_mode_selector(train, config=ModeSelectorConfig(**SMALL, num_clusters=4),
                                   train=TrainConfig(steps=800, batch_size=32, lr=1e-3, progress=False),
                                   coverage_anchor="global")
    signs = []
    for part in (train[train.get((keys.VALIDATION, "object")) == s] for s in range(4)):
        with torch.no_grad():
            gen = model.generate_all(part.get(keys.OBS_FEATURES)[:1], sample=False)[0]
        signs.append(torch.sign((gen * u).flatten(1).sum(-1)))
    # each cluster generates the same mode on every training scene, and both modes have clusters
    assert all(torch.equal(s, signs[0]) for s in signs), signs
    assert set(signs[0].tolist()) == {-1.0, 1.0}, signs
    # on the scene it never saw, each cluster generates its mode too
    with torch.no_grad():
        gen = model.generate_all(new.get(keys.OBS_FEATURES)[:1], sample=False)[0]
    assert torch.equal(torch.sign((gen * u).flatten(1).sum(-1)), signs[0]), (gen * u).flatten(1).sum(-1)


def test_cluster_direction_agreement_tells_one_meaning_everywhere_from_an_order_per_scene():
    from actaim2.modules.mode_selector import cluster_direction_agreement

    data, _ = _shared_modes(scenes=3)
    scene, mode = data.get((keys.VALIDATION, "object")), data.get((keys.VALIDATION, "mode"))
    obs, eps = data.get(keys.OBS_FEATURES), data.get(keys.TASK_EMBEDDING)

    class Fixed:
        """Cluster k generates the mean embedding of mode order[s][k] on scene s."""

        def __init__(self, order):
            self.order = order

        def generate_all(self, o, sample=False):
            s = int(scene[(obs == o[0]).flatten(1).all(1)][0])
            return torch.stack([eps[(scene == s) & (mode == m)].mean(0) for m in self.order[s]])[None]

    assert cluster_direction_agreement(Fixed([[0, 1, 0, 1]] * 3), data) == 1.0
    # scene 2 orders its clusters the other way round: each cluster agrees on two scenes of three
    assert cluster_direction_agreement(Fixed([[0, 1, 0, 1], [0, 1, 0, 1], [1, 0, 1, 0]]), data) == pytest.approx(2 / 3)
    # a scene with one direction only casts no vote; with fewer than two voting scenes there is no answer
    one_way = data[~((scene == 1) & (mode == 1)) & ~((scene == 2) & (mode == 1))]
    assert cluster_direction_agreement(Fixed([[0, 1, 0, 1]] * 3), one_way) is None


def test_training_follows_its_seed_whatever_the_global_generator_holds():
    data = _two_scenes(n_per_mode=4)

    def trained(seed, global_seed):
        torch.manual_seed(global_seed)  # what ran before in the process
        model, _ = train_mode_selector(data, config=ModeSelectorConfig(**SMALL, num_clusters=2),
                                       train=TrainConfig(steps=10, batch_size=8, seed=seed, progress=False),
                                       obs_noise=0.5)
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    assert torch.equal(trained(0, 1), trained(0, 2))
    assert not torch.equal(trained(0, 1), trained(1, 1))


# --- the spatial decoder and the observation-free prior ---------------------------------------------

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


def test_prior_without_the_observation_is_the_same_for_every_object():
    model = ModeSelector(ModeSelectorConfig(**SMALL, prior_observation=False))
    prior = model.prior.module
    for net in (prior.mean, prior.scale):  # away from the zero start, so that a dependence would show
        torch.nn.init.normal_(net.out[-1].weight)
    y = torch.randn(4, SMALL["y_dim"])
    a, b = prior(y, torch.randn(4, 3, 8)), prior(y, torch.randn(4, 3, 8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    seeing = ModeSelector(ModeSelectorConfig(**SMALL)).prior.module
    torch.nn.init.normal_(seeing.mean.out[-1].weight)
    assert not torch.allclose(seeing(y, torch.randn(4, 3, 8))[0], seeing(y, torch.randn(4, 3, 8))[0])


def test_prior_without_the_latent_ignores_y_so_training_fits_the_prior_that_generates(tmp_path):
    with pytest.raises(ValueError, match="prior_latent and prior_observation cannot both be False"):
        ModeSelectorConfig(**SMALL, prior_latent=False, prior_observation=False)
    cfg = ModeSelectorConfig(**SMALL, prior_latent=False)
    model = ModeSelector(cfg)
    prior = model.prior.module
    for net in (prior.mean, prior.scale):  # away from the zero start, so that a dependence would show
        torch.nn.init.normal_(net.out[-1].weight)
    obs = torch.randn(4, 3, 8)
    a, b = prior(torch.randn(4, SMALL["y_dim"]), obs), prior(torch.randn(4, SMALL["y_dim"]), obs)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.allclose(prior(torch.zeros(4, SMALL["y_dim"]), torch.randn(4, 3, 8))[0], a[0])
    # generation is deterministic at the prior's mean whatever y is given, and the config survives a checkpoint
    g1 = model.generate(obs, 2, y=torch.randn(4, SMALL["y_dim"]), sample=False)
    g2 = model.generate(obs, 2, y=torch.randn(4, SMALL["y_dim"]), sample=False)
    assert torch.equal(g1, g2)
    torch.save({"model": model.state_dict(), "config": cfg.to_dict()}, tmp_path / "ms.pt")
    loaded = load_mode_selector(tmp_path / "ms.pt")
    assert loaded.config.prior_latent is False
    assert torch.allclose(loaded.generate(obs, 2, sample=False), g1)
    # the ELBO's x term then reads the prior only through O and c: every parameter still learns
    data = TensorDict({keys.OBS_FEATURES: obs, keys.TASK_EMBEDDING: torch.randn(4, 3, 8)}, [4])
    out = ModeSelectorLoss(model)(data)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert not [n for n, p in model.named_parameters() if p.grad is None]


def _part_scenes(n_scenes: int, per_mode: int, *, seed: int) -> TensorDict:
    """Scenes of one 8 x 8 view (RGB + depth) with a 2 x 2 part at a random place; its two modes move the
    part nearer the camera (depth - 0.3, colour + 0.2) or away (depth + 0.3, colour - 0.2)."""
    g = torch.Generator().manual_seed(seed)
    obs, emb, mode = [], [], []
    for _ in range(n_scenes):
        img = torch.zeros(4, 8, 8)
        img[3] = 1.0
        r, c = torch.randint(0, 7, (2,), generator=g).tolist()
        img[:3, r:r + 2, c:c + 2] = 0.5
        img[3, r:r + 2, c:c + 2] = 0.7
        for m, sign in enumerate((1.0, -1.0)):
            change = torch.zeros(4, 8, 8)
            change[:3, r:r + 2, c:c + 2] = 0.2 * sign
            change[3, r:r + 2, c:c + 2] = -0.3 * sign
            for _ in range(per_mode):
                obs.append(img.flatten())
                emb.append((change * (1 + 0.05 * torch.randn(4, 8, 8, generator=g))).flatten())
                mode.append(m)
    td = TensorDict({keys.OBS_FEATURES: torch.stack(obs)[:, None], keys.TASK_EMBEDDING: torch.stack(emb)[:, None]},
                    [len(obs)])
    td.set((keys.VALIDATION, "mode"), torch.tensor(mode))
    return td


@pytest.mark.slow
def test_spatial_decoder_generates_both_modes_of_an_unseen_scene():
    """The part of an unseen scene sits where no training scene had it: the convolutions place both of its
    modes there (each mode's true change is the best match of some cluster's generation, cosine > 0.95 on
    all four unseen scenes), where the transformer over the flattened features, trained alike, misses
    them (under 0.8 on three of the four when this was written)."""
    train = _part_scenes(12, 16, seed=0)
    test = _part_scenes(4, 1, seed=1)
    best = {}
    for decoder in ("spatial", "transformer"):
        cfg = ModeSelectorConfig(num_views=1, obs_dim=256, embedding_dim=256, hidden=64, x_dim=4, y_dim=4,
                                 num_clusters=2, decoder=decoder,
                                 spatial_grid=(4, 8, 8) if decoder == "spatial" else None)
        model, _ = train_mode_selector(train, config=cfg, train=TrainConfig(steps=600, batch_size=64, lr=2e-3,
                                                                            progress=False, seed=0))
        scores = []
        with torch.no_grad():
            for s in range(0, 8, 2):
                obs = test.get(keys.OBS_FEATURES)[s:s + 1]
                gen = torch.nn.functional.normalize(model.generate_all(obs, sample=False)[0].flatten(1), dim=1)
                true = torch.nn.functional.normalize(test.get(keys.TASK_EMBEDDING)[s:s + 2].flatten(1), dim=1)
                scores.append((true @ gen.T).max(1).values.min().item())
        best[decoder] = scores
    assert min(best["spatial"]) > 0.95, best
    assert sum(v < 0.8 for v in best["transformer"]) >= 2, best


def test_vqvae_spatial_decoder_trains_resumes_and_is_checked(tmp_path):
    from actaim2.modules.vqvae import (
        VQVAEConfig,
        load_vqvae_mode_selector,
        train_vqvae_mode_selector,
    )

    with pytest.raises(ValueError, match="unknown decoder 'transformer'"):
        VQVAEConfig(num_views=1, obs_dim=256, embedding_dim=256, decoder="transformer")
    with pytest.raises(ValueError, match="needs spatial_grid"):
        VQVAEConfig(num_views=1, obs_dim=256, embedding_dim=256, decoder="spatial")
    data = _part_scenes(4, 8, seed=0)
    cfg = VQVAEConfig(num_views=1, obs_dim=256, embedding_dim=256, num_clusters=2, hidden=32, decoder="spatial",
                      spatial_grid=(4, 8, 8))
    model, history = train_vqvae_mode_selector(data, config=cfg, checkpoint=tmp_path / "vq.pt",
                                               train=TrainConfig(steps=20, batch_size=16, progress=False))
    assert len(history) and all(torch.isfinite(torch.tensor(h["loss"])) for h in history)
    loaded = load_vqvae_mode_selector(tmp_path / "vq.pt")
    obs = data.get(keys.OBS_FEATURES)[:3]
    assert loaded.config.spatial_grid == (4, 8, 8)
    assert torch.allclose(loaded.generate_all(obs, sample=False), model.generate_all(obs, sample=False))
    from actaim2.modules.vqvae import evaluate_vqvae_mode_selector

    report = evaluate_vqvae_mode_selector(model, data)
    assert report["n"] == data.shape[0] and {"clusters_used", "nmi", "ari"} <= set(report)
    with pytest.raises(KeyError, match="needs the validation labels"):
        evaluate_vqvae_mode_selector(model, data.exclude(keys.VALIDATION))


def test_pipeline_gives_both_mode_selectors_one_decoder():
    from actaim2.pipeline import PipelineConfig, mode_selector_configs

    ms, vq = mode_selector_configs(PipelineConfig(), 5, 1024, 1024, grid=(4, 16, 16))
    assert (ms.decoder, vq.decoder, ms.spatial_grid, vq.spatial_grid) == ("transformer", "mlp", None, None)
    ms, vq = mode_selector_configs(PipelineConfig.categories(), 5, 1024, 1024, grid=(4, 16, 16))
    assert (ms.decoder, vq.decoder, ms.spatial_grid, vq.spatial_grid) == ("spatial", "spatial", (4, 16, 16), (4, 16, 16))
    assert (ms.num_clusters, vq.num_clusters) == (8, 8)
    with pytest.raises(ValueError, match="needs features that are an image grid"):
        mode_selector_configs(PipelineConfig.categories(), 5, 512, 512, grid=None)
    ms, _ = mode_selector_configs(PipelineConfig(mode_selector_prior_latent=False), 5, 1024, 1024)
    assert (ms.prior_latent, ms.prior_observation) == (False, True)


def test_resuming_a_checkpoint_with_another_decoder_names_the_difference(tmp_path):
    from actaim2.modules.vqvae import VQVAEConfig, train_vqvae_mode_selector

    data = _part_scenes(2, 4, seed=0)
    sizes = dict(num_views=1, obs_dim=256, embedding_dim=256, num_clusters=2, hidden=32)
    quick = TrainConfig(steps=4, batch_size=8, progress=False)
    train_vqvae_mode_selector(data, config=VQVAEConfig(**sizes), train=quick, checkpoint=tmp_path / "vq.pt")
    with pytest.raises(ValueError, match=r"vq.pt: the checkpoint was trained with another model config "
                                         r"\(decoder='mlp', not 'spatial'"):
        train_vqvae_mode_selector(data, config=VQVAEConfig(**sizes, decoder="spatial", spatial_grid=(4, 8, 8)),
                                  train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "vq.pt")


def test_resuming_a_mode_selector_under_other_coverage_options_is_refused(tmp_path):
    data = synthetic_modes(64, num_views=3, obs_dim=8, embedding_dim=8, seed=0)
    cfg = ModeSelectorConfig(**SMALL, num_clusters=2)
    quick = TrainConfig(steps=4, batch_size=16, progress=False)
    train_mode_selector(data, config=cfg, train=quick, checkpoint=tmp_path / "ms.pt")
    with pytest.raises(ValueError, match=r"ms.pt: the checkpoint was trained with another loss config "
                                         r"\(coverage_anchor='scene', not 'global'; coverage_weight=1.0, not 0.0\)"):
        train_mode_selector(data, config=cfg, train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "ms.pt",
                            coverage_weight=0.0, coverage_anchor="global")
    from actaim2.training import ResumeRefused

    with pytest.raises(ResumeRefused, match=r"ms.pt: the checkpoint was trained with another model config "
                                            r"\(prior_latent=True, not False\)"):
        train_mode_selector(data, config=dataclasses.replace(cfg, prior_latent=False),
                            train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "ms.pt")
    train_mode_selector(data, config=cfg, train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "ms.pt")
    assert torch.load(tmp_path / "ms.pt", weights_only=False)["step"] == 8
    # without a config of its own, a resumed run takes the checkpoint's
    model, _ = train_mode_selector(data, train=dataclasses.replace(quick, steps=10), checkpoint=tmp_path / "ms.pt")
    assert model.config.num_clusters == 2


def test_with_generated_embeddings_adds_each_samples_cluster_generation_and_leaves_the_global_generator():
    """The action predictor's samples, then a copy whose embedding is the mode selector's draw for the cluster
    it assigns each sample: the same draws for the same seed, whatever torch's global generator holds."""
    from actaim2.collectors.training_data import with_generated_embeddings

    model = ModeSelector(ModeSelectorConfig(**SMALL, num_clusters=4)).eval()
    modes = synthetic_modes(6, num_modes=2, num_views=3, obs_dim=8, embedding_dim=8)
    data = TensorDict({keys.OBS_FEATURES: modes.get(keys.OBS_FEATURES),
                       keys.TASK_EMBEDDING: modes.get(keys.TASK_EMBEDDING).flatten(1),  # flattened, as stored
                       keys.STAGE: torch.arange(6) % 4, keys.SAMPLE_WEIGHT: torch.linspace(0.5, 1.0, 6)}, [6])
    torch.manual_seed(5)
    out = with_generated_embeddings(data, model, seed=3)
    after = torch.rand(1)
    torch.manual_seed(5)
    assert torch.equal(torch.rand(1), after)  # the draws did not touch the global generator
    assert out.shape == (12,) and torch.equal(out[:6].get(keys.TASK_EMBEDDING), data.get(keys.TASK_EMBEDDING))
    for k in (keys.OBS_FEATURES, keys.STAGE, keys.SAMPLE_WEIGHT):  # everything else copied with the samples
        assert torch.equal(out[6:].get(k), data.get(k))
    gen = out[6:].get(keys.TASK_EMBEDDING)
    assert gen.shape == (6, 24) and not torch.allclose(gen, data.get(keys.TASK_EMBEDDING))
    # each copy is a draw of the cluster its real embedding is assigned to
    pairs = TensorDict({keys.OBS_FEATURES: data.get(keys.OBS_FEATURES),
                        keys.TASK_EMBEDDING: data.get(keys.TASK_EMBEDDING).reshape(6, 3, 8)}, [6])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(3)
        clusters = model.assign(pairs)
        expected = model.generate(pairs.get(keys.OBS_FEATURES), clusters, sample=True)
    assert torch.allclose(gen, expected.reshape(6, 24), atol=1e-5)  # (batched apart: float rounding)
    assert torch.equal(with_generated_embeddings(data, model, seed=3).get(keys.TASK_EMBEDDING), out.get(keys.TASK_EMBEDDING))
    assert not torch.equal(with_generated_embeddings(data, model, seed=4)[6:].get(keys.TASK_EMBEDDING), gen)
    with pytest.raises(KeyError, match="needs \\['obs_features'\\]"):
        with_generated_embeddings(data.exclude(keys.OBS_FEATURES), model)

"""Training the conditional GMVAE mode selector on synthetic conditional mixtures: modes recovered, resumed runs, seeds."""

import dataclasses

import pytest
import torch
from conftest import SMALL_MODE_SELECTOR as SMALL
from conftest import part_scenes, two_scenes

from actaim2 import keys
from actaim2.modules.mode_selector import ModeSelectorConfig, synthetic_modes
from actaim2.trainers import (
    ResumeRefused,
    TrainConfig,
    evaluate_mode_selector,
    load_mode_selector,
    train_mode_selector,
)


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


@pytest.mark.slow
def test_a_small_scenes_modes_are_reconstructed_and_told_apart():
    # without standardised inputs the small scene's changes would drown in the features
    torch.manual_seed(0)
    data = two_scenes()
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


@pytest.mark.slow
def test_coverage_makes_every_cluster_generate_one_of_the_scenes_modes():
    # the ELBO alone trains a cluster's prior only where its samples are: for the other scene it
    # generates what the networks extrapolate, and such embeddings executed as failures in the demo
    data = two_scenes()
    scene, mode = data.get((keys.VALIDATION, "object")), data.get((keys.VALIDATION, "mode"))
    eps = data.get(keys.TASK_EMBEDDING)
    K = 4
    report = {}

    def generated_distances(coverage_weight):
        torch.manual_seed(0)
        model, _ = train_mode_selector(data, config=ModeSelectorConfig(**SMALL, num_clusters=K),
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
    # without it, some cluster generates an embedding farther from both of a scene's modes (0.70 of the
    # modes' size when this was written)
    assert max(float(d.min(1).values.max()) for d in generated_distances(0.0)) > 0.6
    # and evaluate_mode_selector tells the two apart with no label (0.27 against 0.48)
    assert report[1.0]["generation_offset_max"] < 0.75 * report[0.0]["generation_offset_max"], report


@pytest.mark.slow
def test_direction_mode_selector_tells_apart_the_modes_of_a_scene_whose_changes_are_tiny():
    # a switch's flips change its embedding about a hundredth as much as a refrigerator's door does
    # (on the six categories' data the plain standardisation generated one flip only; these two small
    # synthetic scenes it still separates): the direction path trains, assigns and generates each mode
    torch.manual_seed(0)
    data = two_scenes(small=0.05)
    model, _ = train_mode_selector(data, config=ModeSelectorConfig(**SMALL, num_clusters=4),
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


def test_training_follows_its_seed_whatever_the_global_generator_holds():
    data = two_scenes(n_per_mode=4)

    def trained(seed, global_seed):
        torch.manual_seed(global_seed)  # what ran before in the process
        model, _ = train_mode_selector(data, config=ModeSelectorConfig(**SMALL, num_clusters=2),
                                       train=TrainConfig(steps=10, batch_size=8, seed=seed, progress=False))
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    assert torch.equal(trained(0, 1), trained(0, 2))
    assert not torch.equal(trained(0, 1), trained(1, 1))


@pytest.mark.slow
def test_spatial_decoder_generates_both_modes_of_an_unseen_scene():
    """The part of an unseen scene sits where no training scene had it: the convolutions place both of its
    modes there (each mode's true change is the best match of some cluster's generation, cosine > 0.95 on
    all four unseen scenes), where the transformer over the flattened features, trained alike, misses
    them (under 0.8 on three of the four when this was written)."""
    train = part_scenes(12, 16, seed=0)
    test = part_scenes(4, 1, seed=1)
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


def test_resuming_a_mode_selector_under_another_coverage_weight_or_config_is_refused(tmp_path):
    data = synthetic_modes(64, num_views=3, obs_dim=8, embedding_dim=8, seed=0)
    cfg = ModeSelectorConfig(**SMALL, num_clusters=2)
    quick = TrainConfig(steps=4, batch_size=16, progress=False)
    train_mode_selector(data, config=cfg, train=quick, checkpoint=tmp_path / "ms.pt")
    with pytest.raises(ValueError, match=r"ms.pt: the checkpoint was trained with another loss config "
                                         r"\(coverage_weight=1.0, not 0.0\)"):
        train_mode_selector(data, config=cfg, train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "ms.pt",
                            coverage_weight=0.0)
    with pytest.raises(ResumeRefused, match=r"ms.pt: the checkpoint was trained with another model config "
                                            r"\(hidden=64, not 32\)"):
        train_mode_selector(data, config=dataclasses.replace(cfg, hidden=32),
                            train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "ms.pt")
    train_mode_selector(data, config=cfg, train=dataclasses.replace(quick, steps=8), checkpoint=tmp_path / "ms.pt")
    assert torch.load(tmp_path / "ms.pt", weights_only=False)["step"] == 8
    # without a config of its own, a resumed run takes the checkpoint's
    model, _ = train_mode_selector(data, train=dataclasses.replace(quick, steps=10), checkpoint=tmp_path / "ms.pt")
    assert model.config.num_clusters == 2

"""The visual success filter: embeddings, thresholds, and the scores of real trajectories."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.collectors.success import (
    SuccessFilter,
    TaskEmbedder,
    classification_report,
    supervised_threshold,
    unsupervised_threshold,
)
from actaim2.modules.encoders import (
    MultiViewEncoder,
    PixelEncoder,
    VGG19Features,
    make_image_encoder,
)


def obs(batch, views=2, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({keys.RGB: torch.randint(0, 255, (batch, views, size, size, 3), generator=g, dtype=torch.uint8),
                       keys.DEPTH: torch.rand(batch, views, size, size, 1, generator=g) + 0.5}, [batch])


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
        scores, labels = [], []
        for amount, direction in [(0.45, 1), (0.45, -1), (0.1, 1), (0.05, -1)]:
            td = env.reset()
            kp = scripted_keyposes(base.assets[0], base.placements[0], "joint_drawer_1", direction, amount=amount)
            td.set(keys.ACTION, kp.to_action()[None])
            nxt = env.step(td)["next"]
            scores.append(float(embed(nxt.clone())[keys.SUCCESS_SCORE][0]))
            labels.append(float(nxt[keys.GT_DELTA].abs().max()) >= 0.3)
        td = env.reset()
        td.set(keys.ACTION, torch.tensor([[[0.3, 0.0, 0.9, 1, 0, 0, 0, 1.0]] * 4]))  # a move in free space
        nxt = env.step(td)["next"]
        scores.append(float(embed(nxt.clone())[keys.SUCCESS_SCORE][0]))
        labels.append(False)
    finally:
        env.close()
    assert labels == [True, True, False, False, False], labels
    assert min(scores[:2]) > max(scores[2:]), scores  # the 45% moves score above the small moves and the no-op
    assert scores[4] < 1e-3  # robot hidden: a trajectory that touches nothing changes nothing

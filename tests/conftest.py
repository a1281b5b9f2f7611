import os

import pytest
import torch

# Procedural objects are written to a per-session cache so tests never touch the user's cache.
os.environ.setdefault("ACTAIM2_CACHE", os.path.join(os.path.dirname(__file__), "..", ".actaim2_cache", "tests"))


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_gpu = pytest.mark.skip(reason="needs CUDA and ManiSkill's GPU simulation")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


def wall_with_bar(n_wall=3000, n_bar=600, seed=0):
    """A cloud of a wall (x = 0.7) and a horizontal bar handle 4 cm in front of it, along y: ``[n_wall + n_bar, 3]``,
    the wall's points first (``from conftest import wall_with_bar``)."""
    g = torch.Generator().manual_seed(seed)
    wall = torch.rand(n_wall, 3, generator=g) * torch.tensor([0.0, 0.6, 0.6]) + torch.tensor([0.7, -0.3, 0.3])
    t = torch.rand(n_bar, generator=g) * 0.16 - 0.08
    ang = torch.rand(n_bar, generator=g) * 2 * torch.pi
    bar = torch.stack([0.66 + 0.007 * torch.cos(ang), t, 0.6 + 0.007 * torch.sin(ang)], -1)
    return torch.cat([wall, bar])


@pytest.fixture(scope="session")
def tmp_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("objects")

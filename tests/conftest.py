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


@pytest.fixture(scope="session")
def tmp_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("objects")

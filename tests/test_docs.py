"""Every tutorial under docs/ runs, at a tiny size."""

import os
import runpy
from pathlib import Path

import pytest

TUTORIALS = sorted((Path(__file__).parent.parent / "docs" / "tutorials").glob("*.py"))


@pytest.mark.slow
@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("ACTAIM2_DOCS_SMALL", "1")
    monkeypatch.setenv("ACTAIM2_DOCS_OUT", str(tmp_path))
    runpy.run_path(str(path), run_name="__main__")
    assert any(tmp_path.iterdir()), f"{path.name} wrote no figure"


def test_docs_index_lists_every_tutorial():
    index = (Path(__file__).parent.parent / "docs" / "README.md").read_text()
    for p in TUTORIALS:
        assert f"tutorials/{p.name}" in index
    assert os.path.exists(Path(__file__).parent.parent / "docs" / "README.md")

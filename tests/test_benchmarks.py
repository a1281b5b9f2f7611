"""The benchmarks and the experiment drivers run end to end at a tiny size and print their JSON (no timing is
asserted)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """``benchmarks/script`` or, where it is not a benchmark, ``experiments/script``, run with ``args``."""
    path = ROOT / "benchmarks" / script
    path = path if path.exists() else ROOT / "experiments" / script
    return subprocess.run([sys.executable, str(path), *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _json(out: subprocess.CompletedProcess) -> dict:
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_collect_workers_benchmark_prints_both_runs():
    res = _json(_run("collect_workers.py", "--json", "--trajectories", "2", "--size", "64", "--points", "2048",
                     "--object", "switch:0"))
    assert res["one_worker"]["workers"] == 1 and res["two_workers"]["workers"] == 2
    for run in (res["one_worker"], res["two_workers"]):
        assert run["trajectories"] >= 2 and run["traj_per_s"] > 0 and 0 <= run["cpu_steal"] <= 1
    assert res["speedups"] == [res["speedup"]] and isinstance(res["same_draws"], bool)


@pytest.mark.slow
def test_collect_benchmark_appends_each_trajectory_with_its_checksums():
    res = _json(_run("collect.py", "--json", "--trajectories", "2", "--size", "32", "--cameras", "1",
                     "--object", "switch:0"))
    assert res["trajectories"] == 2 and res["finite_actions"] == 1.0
    assert res["integrity_s"] > 0 and 0 < res["ratio_without_integrity"] < res["ratio"]


def test_collect_workers_benchmark_rejects_an_odd_count():
    out = _run("collect_workers.py", "--trajectories", "3", timeout=120)
    assert out.returncode == 2 and "even number" in out.stderr


@pytest.mark.slow
def test_sampler_success_benchmark_reports_each_sampler_and_the_reach_split():
    from actaim2.modules.contact_graspnet import find_contact_graspnet_checkpoint

    samplers = ["random", "grasp"] + (["grasp_cgn"] if find_contact_graspnet_checkpoint() else [])
    res = _json(_run("sampler_success.py", "--json", "--objects", "switch:0", "--per-object", "1",
                     "--camera-size", "64", "--points", "2048", "--samplers", *samplers))
    assert set(res["samplers"]) == set(samplers)
    for s in res["samplers"].values():
        row = s["by_object"]["switch:0"]
        assert row["success_rate"] in (0.0, 1.0) and row["all_reached_rate"] in (0.0, 1.0)
        assert bool(row["modes"]) == (row["success_rate"] == 1.0)  # the modes of its one trajectory, if it succeeded
        assert all(m[:-1].isdigit() and m[-1] in "+-" for m in row["modes"])
        split = [row["success_rate_all_reached"], row["success_rate_missed_one"]]
        assert split.count(None) == 1  # one trajectory: it reached all four key poses or it did not


def test_sampler_success_benchmark_rejects_options_that_are_not_json():
    out = _run("sampler_success.py", "--grasp-options", "{x", timeout=120)
    assert out.returncode == 2 and "not JSON" in out.stderr


@pytest.mark.slow
def test_scripted_modes_benchmark_finds_the_refrigerator_door_that_opens_only_when_light():
    res = _json(_run("scripted_modes.py", "--json", "--objects", "refrigerator:1", "--densities", "1000", "300"))
    heavy, light = (res["densities"][d]["objects"]["refrigerator:1"] for d in ("1000", "300"))
    assert heavy["possible"] == light["possible"] == 4
    assert "1+" not in heavy["modes"] and "1+" in light["modes"]  # the upper door's pull opens it only at 300
    assert res["densities"]["300"]["total"] == len(light["modes"])


def test_scripted_modes_benchmark_rejects_a_density_that_is_not_positive():
    out = _run("scripted_modes.py", "--densities", "0", timeout=120)
    assert out.returncode == 2 and "positive" in out.stderr


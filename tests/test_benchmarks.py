"""The worker benchmark runs end to end at a tiny size and prints its JSON (no timing is asserted)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_collect_workers_benchmark_prints_both_runs():
    cmd = [sys.executable, str(ROOT / "benchmarks" / "collect_workers.py"), "--json", "--trajectories", "2",
           "--size", "64", "--points", "2048", "--object", "switch:0"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["one_worker"]["workers"] == 1 and res["two_workers"]["workers"] == 2
    for run in (res["one_worker"], res["two_workers"]):
        assert run["trajectories"] >= 2 and run["traj_per_s"] > 0 and 0 <= run["cpu_steal"] <= 1
    assert res["speedups"] == [res["speedup"]] and isinstance(res["same_draws"], bool)


def test_collect_workers_benchmark_rejects_an_odd_count():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "collect_workers.py"), "--trajectories", "3"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 2 and "even number" in out.stderr

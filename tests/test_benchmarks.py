"""The benchmarks run end to end at a tiny size and print their JSON (no timing is asserted)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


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


def test_keypose_error_benchmark_names_what_a_folder_that_is_not_a_run_lacks(tmp_path):
    out = _run("keypose_error.py", "--run", str(tmp_path), timeout=120)
    assert out.returncode == 2 and "not a pipeline run" in out.stderr and "action_predictor.pt" in out.stderr


def test_keypose_error_recolour_changes_only_the_rgb_of_occupied_pixels():
    import importlib.util

    import torch

    spec = importlib.util.spec_from_file_location("keypose_error", ROOT / "benchmarks" / "keypose_error.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    views = torch.rand(2, 5, 10, 8, 8)
    views[..., 9, :, :] = (torch.rand(2, 5, 8, 8) > 0.5).float()  # occupancy
    views[..., :7, :, :] *= views[..., 9:10, :, :]  # empty pixels: 0 but the pixel-location channels
    occ = views[:, :, 9:10] > 0
    for how in bench.COLOURS:
        got = bench.recolour(views, how)
        assert torch.equal(got[:, :, 3:], views[:, :, 3:])  # depth, coordinates, pixel location, occupancy
        assert torch.equal(torch.where(occ, 0.0, got[:, :, :3]), torch.zeros_like(got[:, :, :3]))
    rgb = views[:, :, :3]
    assert torch.equal(bench.recolour(views, "as_is"), views)
    assert torch.allclose(bench.recolour(views, "swap")[:, :, :3], rgb.flip(2))
    assert torch.allclose(bench.recolour(views, "gray")[:, :, 0], rgb.mean(2))
    assert torch.allclose(bench.recolour(views, "dark")[:, :, :3], 0.6 * rgb)
    assert not bench.recolour(views, "none")[:, :, :3].any()
    with pytest.raises(ValueError, match="'sepia' is not one of"):
        bench.recolour(views, "sepia")


def test_retrain_mode_selector_benchmark_names_what_a_folder_that_is_not_a_run_lacks(tmp_path):
    out = _run("retrain_mode_selector.py", "--run", str(tmp_path), "--out", str(tmp_path / "new"), timeout=120)
    assert out.returncode == 2 and "not a finished pipeline run" in out.stderr and "summary.json" in out.stderr
    assert not (tmp_path / "new").exists()


def test_retrain_mode_selector_benchmark_refuses_the_cgmvae_options_for_the_vqvae(tmp_path):
    out = _run("retrain_mode_selector.py", "--run", str(tmp_path), "--out", str(tmp_path / "new"), "--model", "vqvae",
               "--coverage-anchor", "global", timeout=120)
    assert out.returncode == 2 and "['--coverage-anchor'] are the CGMVAE's options" in out.stderr
    out = _run("retrain_mode_selector.py", "--run", str(tmp_path), "--out", str(tmp_path / "new"), "--model", "vqvae",
               "--no-prior-latent", timeout=120)
    assert out.returncode == 2 and "['--no-prior-latent'] are the CGMVAE's options" in out.stderr
    out = _run("retrain_mode_selector.py", "--run", str(tmp_path), "--out", str(tmp_path / "new"),
               "--no-prior-latent", "--no-prior-observation", timeout=120)
    assert out.returncode == 2 and "leaves the cluster prior no input" in out.stderr
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("option", [["--steps", "0"], ["--batch-size", "0"]])
def test_retrain_mode_selector_benchmark_refuses_no_steps_or_an_empty_batch(tmp_path, option):
    out = _run("retrain_mode_selector.py", "--run", str(tmp_path), "--out", str(tmp_path / "new"), *option, timeout=120)
    assert out.returncode == 2 and "--steps and --batch-size must be 1 or more" in out.stderr
    assert not (tmp_path / "new").exists()


def test_cluster_generations_benchmark_names_what_a_folder_that_is_not_a_run_lacks(tmp_path):
    out = _run("cluster_generations.py", "--run", str(tmp_path), timeout=120)
    assert out.returncode == 2 and "lacks ['data', 'mode_selector.pt', 'vqvae.pt']" in out.stderr


def test_cluster_generations_labels_each_generation_by_its_nearest_real_embedding():
    import importlib.util

    import torch

    spec = importlib.util.spec_from_file_location("cluster_generations", ROOT / "benchmarks" / "cluster_generations.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    real = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]], [[-1.0, 0.0]]])  # [N, V, D]
    labels = [mod.mode_label(m, o) for m, o in ((0, "door:0"), (1, "door:1"), (3, "door:0"))]
    assert labels == ["0+:0", "0-:1", "1-:0"]
    gen = torch.tensor([[[5.0, 1.0]], [[0.1, 2.0]], [[-3.0, -0.5]]])  # by cosine, not by distance
    assert mod.nearest_labels(gen, real, labels) == ["0+:0", "0-:1", "1-:0"]
    with pytest.raises(ValueError, match="one label per real embedding"):
        mod.nearest_labels(gen, real, labels[:2])


def _embedding_transfer():
    import importlib.util

    spec = importlib.util.spec_from_file_location("embedding_transfer", ROOT / "benchmarks" / "embedding_transfer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_embedding_transfer_guesses_a_direction_from_another_instance_by_what_each_reading_keeps():
    import torch

    mod = _embedding_transfer()
    # two instances of a category: each moves its part up or down in depth, in other pixels than the other's,
    # with a colour change of the same pattern either way
    recs, embs = [], []
    for obj, (r, c) in (("door:0", (0, 0)), ("door:1", (8, 8))):
        for way, sign in (("0+", 1.0), ("0-", -1.0), ("0-", -1.0)):
            g = torch.zeros(2, 4, 16, 16)  # two cameras
            g[:, 3, r:r + 8, c:c + 8] = sign * 0.1
            g[:, :3, r:r + 8, c:c + 8] = 0.5
            recs.append({"object": obj, "way": way, "id": str(len(recs))})
            embs.append(g.flatten(1))  # [cameras, features]
    emb = torch.stack(embs)
    res = mod.transfer(recs, emb, recs, emb, readings=mod.READINGS, neighbours=1, leave_instance_out=True)
    assert {r: v["queries"] for r, v in res.items()} == dict.fromkeys(mod.READINGS, 6)
    # the depth signs carry the direction across instances; whole grids that share no pixel do not
    assert res["depth"]["balanced_accuracy"] == 1.0 and res["pool1"]["balanced_accuracy"] == 1.0
    assert res["depth"]["by_way"]["door:1"] == {"0+": {"+": 1}, "0-": {"-": 2}}
    assert res["whole"]["balanced_accuracy"] < 1.0
    # against its own instance (no instance left out) the whole grid finds its direction again
    own = mod.transfer(recs, emb, recs, emb, readings=("whole",), neighbours=1, leave_instance_out=False)
    assert own["whole"]["balanced_accuracy"] == 1.0
    assert mod.balanced_accuracy(["+", "-", "-", "-"], ["-", "-", "-", "-"]) == 0.5  # leaning to one way is chance
    with pytest.raises(ValueError, match="unknown reading"):
        mod.read_embedding(emb, "pool3")
    with pytest.raises(ValueError, match="one direction per candidate"):
        mod.guess_directions(emb[:1].flatten(1), emb.flatten(1), ["+"], torch.ones(1, 6, dtype=torch.bool))


def test_embedding_transfer_benchmark_refuses_a_folder_that_is_not_a_dataset_and_a_grid_reading_of_vgg(tmp_path):
    out = _run("embedding_transfer.py", "--data", str(tmp_path), timeout=120)
    assert out.returncode == 2 and "not a collection's dataset folder" in out.stderr
    out = _run("embedding_transfer.py", "--data", str(tmp_path), "--encoder", "vgg19-random", "--readings", "pool4",
               timeout=120)
    assert out.returncode == 2 and "read the pixels encoder's grid" in out.stderr


def test_embedding_transfer_keeps_the_first_successes_of_each_way():
    mod = _embedding_transfer()
    recs = [{"object": o, "way": w, "id": str(i)} for i, (o, w) in
            enumerate([("a:0", "0+"), ("a:0", "0+"), ("a:0", "0-"), ("a:1", "0+"), ("a:0", "0+")])]
    assert [r["id"] for r in mod.first_per_way(recs, 1)] == ["0", "2", "3"]
    assert mod.first_per_way(recs, None) == recs


def test_embedding_transfer_benchmark_refuses_datasets_whose_embeddings_do_not_compare(tmp_path):
    for name, encoder in (("a", "pixels(16x16, rgb+depth)"), ("b", "vgg19")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "meta.json").write_text(json.dumps({"num_cameras": 5, "encoder": encoder}))
    out = _run("embedding_transfer.py", "--data", str(tmp_path / "a"), "--heldout", str(tmp_path / "b"), timeout=120)
    assert out.returncode == 2 and "differ in encoder" in out.stderr

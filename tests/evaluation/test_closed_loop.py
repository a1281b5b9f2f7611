"""Closed-loop metrics, the VQ-VAE baseline, the policy module, and the pipeline end to end."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from actaim2 import keys
from actaim2.evaluation.closed_loop import (
    compare_methods,
    comparison_table,
    discovery_curve,
    evaluate_methods,
    markdown_tables,
    merge_results,
    mode_metrics,
    resampled_metrics,
    wilson_interval,
)


def test_mode_metrics():
    eps = [[0.4, 0.0], [-0.35, 0.0], [0.0, 0.5], [0.0, -0.6], [0.1, 0.0]]
    m = mode_metrics(eps)
    assert m["n"] == 5 and m["ssr"] == 0.8 and m["modes_total"] == 4
    assert m["modes_found"] == 4 and m["normalized_entropy"] == 1.0  # every mode once: maximal spread
    one = mode_metrics([[0.4, 0.0]] * 3 + [[0.0, 0.0]])
    assert one["modes_found"] == 1 and one["normalized_entropy"] == 0.0 and one["ssr"] == 0.75
    two = mode_metrics([[0.4, 0.0], [0.0, 0.4]])
    assert math.isclose(two["normalized_entropy"], math.log(2) / math.log(4), abs_tol=1e-4)
    with pytest.raises(ValueError, match="at least one"):
        mode_metrics([])
    assert m["successes"] == 4 and m["ssr_ci"][0] < 0.8 < m["ssr_ci"][1]
    res = {"categories": {"door": {"actaim2": {**m}}}, "overall": {"actaim2": {**m}}}
    lo, hi = m["ssr_ci"]
    assert f"| actaim2 | 0.800 ({lo:.2f}-{hi:.2f}) | 5 | 4.00 | 4.00 | 1.000 |" in markdown_tables(res)


def test_wilson_interval_narrows_with_episodes_and_stays_in_range():
    few, many = wilson_interval(6, 8), wilson_interval(60, 80)
    assert few[0] < many[0] < 0.75 < many[1] < few[1]  # same rate, ten times the episodes: narrower
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0
    assert 0.0 < wilson_interval(0, 5)[1] < 0.5 and 0.5 < wilson_interval(5, 5)[0] < 1.0  # no success is not a sure 0
    # 35 of 48 against 36 of 48: the intervals overlap almost wholly, the gap is noise
    a, b = wilson_interval(35, 48), wilson_interval(36, 48)
    assert a[1] > b[0] and b[1] > a[0]
    for bad in ((3, 0), (5, 4), (-1, 4)):
        with pytest.raises(ValueError):
            wilson_interval(*bad)


def test_resampled_metrics_of_the_episodes_themselves_are_mode_metrics():
    import numpy as np

    rng = np.random.default_rng(0)
    for _ in range(50):
        n, J = int(rng.integers(1, 20)), int(rng.integers(1, 4))
        d = rng.uniform(-0.6, 0.6, (n, J)) * (rng.random((n, 1)) < 0.7)  # some episodes move nothing
        m, r = mode_metrics(d.tolist()), resampled_metrics(d, np.arange(n)[None])
        assert math.isclose(m["ssr"], r["ssr"][0], abs_tol=1e-4) and m["modes_found"] == r["modes_found"][0]
        assert math.isclose(m["normalized_entropy"], r["normalized_entropy"][0], abs_tol=1e-4)
    with pytest.raises(ValueError, match="episodes, joints"):
        resampled_metrics([], np.zeros((1, 1), dtype=int))


def _result(per_method: dict) -> dict:
    """An evaluate_methods-shaped result with the same episodes on two objects."""
    objects = {o: {name: {**mode_metrics(d), "deltas": d} for name, d in per_method.items()}
               for o in ("door:0", "door:1")}
    return {"objects": objects, "gt_threshold": 0.3}


def test_compare_methods_tells_ahead_from_tied_and_judges_the_goal():
    every_mode = [[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]] * 8  # 32 episodes, 4 modes, all succeed
    one_mode = [[0.5, 0.0]] * 32
    res = _result({"actaim2": every_mode, "grasp": one_mode, "twin": every_mode})
    c = compare_methods(res, resamples=500)
    g, t = c["baselines"]["grasp"], c["baselines"]["twin"]
    assert g["modes_found"]["difference"] == 3.0 and g["modes_found"]["verdict"] == "ahead"
    assert g["normalized_entropy"]["verdict"] == "ahead" and g["ssr"]["verdict"] == "tied"  # both always succeed
    assert g["modes_found"]["interval"][0] > 0
    assert all(t[k]["verdict"] == "tied" and t[k]["difference"] == 0.0 for k in t)
    assert not c["goal_met"]  # tied with its twin on modes
    assert compare_methods(_result({"actaim2": every_mode, "grasp": one_mode}), resamples=500)["goal_met"]
    # half the successes of a baseline that always succeeds: behind on ssr, so the goal is not met
    half = [[0.5, 0.0], [0.0, 0.0], [-0.5, 0.0], [0.0, 0.0], [0.0, 0.5], [0.0, 0.0], [0.0, -0.5], [0.0, 0.0]] * 4
    worse = compare_methods(_result({"actaim2": half, "grasp": one_mode}), resamples=500)
    assert worse["baselines"]["grasp"]["ssr"]["verdict"] == "behind" and not worse["goal_met"]
    md = markdown_tables({"categories": {}, "overall": {}, "comparison": c})
    assert "| grasp | +0.000" in md and "+3.000" in md and "**not met**" in md


def test_compare_methods_calls_a_float_residue_a_tie():
    # modes found 0, 2, 4 against 1, 4, 1: the same mean, but a third added up in that order leaves 2e-16
    ways = {0: [[0.0, 0.0]], 1: [[0.5, 0.0]], 2: [[0.5, 0.0], [-0.5, 0.0]],
            4: [[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]]}
    objects = {}
    for o, (a, b) in enumerate([(0, 1), (2, 4), (4, 1)]):
        da, db = ways[a] * (200 // len(ways[a])), ways[b] * (200 // len(ways[b]))  # no resample misses a way
        objects[f"door:{o}"] = {"actaim2": {**mode_metrics(da), "deltas": da}, "grasp": {**mode_metrics(db), "deltas": db}}
    row = compare_methods({"objects": objects, "gt_threshold": 0.3}, resamples=200)["baselines"]["grasp"]
    assert row["modes_found"]["difference"] == 0.0 and row["modes_found"]["interval"] == [0.0, 0.0]
    assert row["modes_found"]["verdict"] == "tied"


def test_discovery_curve_is_the_mean_over_every_choice_of_episodes():
    import itertools

    import numpy as np

    rng = np.random.default_rng(1)
    for _ in range(10):
        n, J = int(rng.integers(1, 8)), int(rng.integers(1, 3))
        d = rng.uniform(-0.6, 0.6, (n, J)) * (rng.random((n, 1)) < 0.7)
        curve = discovery_curve(d)
        for b in range(1, n + 1):  # every subset of b episodes, counted out
            found = [mode_metrics(d[list(sub)].tolist())["modes_found"] for sub in itertools.combinations(range(n), b)]
            assert math.isclose(curve[b - 1], float(np.mean(found)), abs_tol=1e-9)
            assert math.isclose(resampled_metrics(d, np.arange(n)[None], budget=b)["modes_at_budget"][0],
                                curve[b - 1], abs_tol=1e-9)
        assert np.all(np.diff(curve) >= -1e-12) and curve[-1] == mode_metrics(d.tolist())["modes_found"]
    assert mode_metrics([[0.5], [-0.5]])["discovery"] == [1.0, 2.0]
    with pytest.raises(ValueError, match="episodes, joints"):
        discovery_curve([])
    with pytest.raises(ValueError, match="budget 3"):
        resampled_metrics([[0.5], [0.0]], np.arange(2)[None], budget=3)


def test_modes_found_in_a_budget_tells_a_fast_finder_from_a_slow_one():
    fast = [[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]] * 8  # 4 modes, each in 8 of the 32 episodes
    slow = [[0.5, 0.0]] * 29 + [[-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]]  # the same 4 modes, 3 of them once
    res = {**_result({"actaim2": fast, "grasp": slow}), "num_clusters": 4}
    c = compare_methods(res, resamples=500)
    assert c["budget"] == 4
    row = c["baselines"]["grasp"]
    assert row["modes_found"]["difference"] == 0.0 and row["modes_found"]["verdict"] == "tied"  # both find all 4
    assert row["modes_at_budget"]["verdict"] == "ahead" and row["modes_at_budget"]["difference"] > 1.2
    assert not c["goal_met"]  # the budget is reported, not judged
    md = markdown_tables({**merge_results(res), "comparison": c})
    assert "modes found in 4 episodes |" in md and "| grasp |" in md
    assert compare_methods(res, resamples=50, budget=32)["budget"] is None  # every episode: modes_found says it
    assert compare_methods(res, resamples=50, budget=33)["budget"] is None  # more than any object had
    with pytest.raises(ValueError, match="at least one episode"):
        compare_methods(res, resamples=50, budget=0)
    one_each = _result({"actaim2": fast[:4], "grasp": slow[:4]})
    assert "modes found in" not in markdown_tables({**merge_results(one_each), "num_clusters": 4})


class _OneJointEnv:
    """A stepwise env stand-in: the last key pose's first action value, clipped, is the joint's change."""

    def reset(self):
        return TensorDict({}, [1])

    def step(self, td):
        delta = td.get(keys.ACTION)[..., :1].clamp(-0.5, 0.5)
        return td.set("next", TensorDict({keys.GT_DELTA: delta, keys.GT_DOF_MASK: torch.ones(1, 1, dtype=torch.bool)},
                                         [1]))

    def close(self):
        pass


def _noisy_policy(td):
    """A policy that draws its key pose from torch's generator, as a sampling mode selector does."""
    return td.set(keys.ACTION, torch.randn(1, 8))


def _evaluate(methods, seed):
    return evaluate_methods(["door:0"], methods, env_fn=lambda o: _OneJointEnv(), num_clusters=2, samples=4,
                            progress=False, seed=seed)


def test_evaluate_methods_seeds_each_method_apart_and_leaves_the_callers_generator():
    noisy = {"policy": _noisy_policy, "conditioned": True}
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    alone = _evaluate({"actaim2": noisy}, seed=0)
    assert torch.equal(torch.rand(3), expected)  # the caller's draws go on as if nothing ran
    after_another = _evaluate({"other": {"policy": _noisy_policy}, "actaim2": noisy}, seed=0)
    d = alone["objects"]["door:0"]["actaim2"]["deltas"]
    assert len(d) == 8 and d == after_another["objects"]["door:0"]["actaim2"]["deltas"]
    assert after_another["objects"]["door:0"]["other"]["deltas"] != d  # each method its own stream
    assert _evaluate({"actaim2": noisy}, seed=1)["objects"]["door:0"]["actaim2"]["deltas"] != d
    # a method that takes another's draws sees the same stream (trainings of one predictor compared alike)
    shared = _evaluate({"other": {**noisy, "draws": "actaim2"}}, seed=0)
    assert shared["objects"]["door:0"]["other"]["deltas"] == d


def test_merge_results_pools_the_episodes_of_repetitions_and_of_methods_run_apart():
    noisy = {"policy": _noisy_policy, "conditioned": True}
    a, b = _evaluate({"actaim2": noisy}, seed=0), _evaluate({"actaim2": noisy}, seed=1)
    other = _evaluate({"grasp": {"policy": _noisy_policy}}, seed=0)
    merged = merge_results(json.loads(json.dumps(a)), b, other)  # JSON-loaded or not
    m = merged["objects"]["door:0"]["actaim2"]
    assert m["deltas"] == a["objects"]["door:0"]["actaim2"]["deltas"] + b["objects"]["door:0"]["actaim2"]["deltas"]
    assert m == {**mode_metrics(m["deltas"]), "deltas": m["deltas"]} and m["n"] == 16
    assert merged["overall"]["actaim2"]["n"] == 16 and merged["categories"]["door"]["grasp"]["n"] == 8
    assert set(compare_methods(merged)["baselines"]) == {"grasp"}
    assert merged["num_clusters"] == 2 and "num_clusters" not in merge_results(a, {**b, "num_clusters": 3})
    with pytest.raises(ValueError, match="gt_thresholds"):
        merge_results(a, {**b, "gt_threshold": 0.5})
    no_episodes = json.loads(json.dumps(b))
    del no_episodes["objects"]["door:0"]["actaim2"]["deltas"]
    with pytest.raises(ValueError, match="no episodes"):
        merge_results(a, no_episodes)
    with pytest.raises(ValueError, match="different methods"):
        merge_results(a, {"objects": {"door:1": other["objects"]["door:0"]}, "gt_threshold": 0.3})
    with pytest.raises(ValueError, match="at least one"):
        merge_results()


def test_merge_results_keeps_the_objects_of_different_runs_apart():
    """Two runs that each find one mode find one each, not two between them; one run's repetitions pool."""
    opens, closes = [[0.5]] * 4, [[-0.5]] * 4
    run_a = _result({"actaim2": opens, "grasp": [[0.0]] * 4})
    run_a_again = _result({"actaim2": opens, "grasp": [[0.5]] * 4})
    run_b = _result({"actaim2": closes, "grasp": [[0.0]] * 4})
    pooled = merge_results(run_a, run_b)
    assert pooled["objects"]["door:1"]["actaim2"]["modes_found"] == 2  # what neither run's models did
    apart = merge_results(run_a, run_a_again, run_b, runs=["a", "a", "b"])
    assert sorted(apart["objects"]) == ["door:0@a", "door:0@b", "door:1@a", "door:1@b"]
    a, b = apart["objects"]["door:1@a"], apart["objects"]["door:1@b"]
    assert a["actaim2"]["n"] == 8 and a["actaim2"]["modes"] == ["0+"] and b["actaim2"]["modes"] == ["0-"]
    assert a["grasp"]["ssr"] == 0.5 and b["grasp"]["ssr"] == 0.0
    assert apart["overall"]["actaim2"]["modes_found"] == 1.0 and list(apart["categories"]) == ["door"]
    assert compare_methods(apart, resamples=50)["objects"] == list(apart["objects"])
    with pytest.raises(ValueError, match="2 run names for 3 results"):
        merge_results(run_a, run_a_again, run_b, runs=["a", "b"])
    with pytest.raises(ValueError, match="without '@'"):
        merge_results(run_a, run_b, runs=["a", "b@c"])
    with pytest.raises(ValueError, match="non-empty"):
        merge_results(run_a, run_b, runs=["a", ""])


def test_compare_methods_can_resample_the_objects_too():
    """A gap that one object of four makes is sure for these objects' episodes, not for other objects."""
    same = {"actaim2": [[0.5]] * 16, "grasp": [[0.5]] * 16}
    objects = {f"door:{i}": {n: {**mode_metrics(d), "deltas": d} for n, d in same.items()} for i in range(3)}
    objects["door:3"] = {"actaim2": {**mode_metrics([[0.5]] * 16), "deltas": [[0.5]] * 16},
                         "grasp": {**mode_metrics([[0.0]] * 16), "deltas": [[0.0]] * 16}}
    res = {"objects": objects, "gt_threshold": 0.3}
    episodes = compare_methods(res, resamples=400)
    both = compare_methods(res, resamples=400, resample_objects=True)
    e, b = episodes["baselines"]["grasp"]["ssr"], both["baselines"]["grasp"]["ssr"]
    assert e["difference"] == b["difference"] == 0.25
    assert e["interval"] == [0.25, 0.25] and e["verdict"] == "ahead"
    assert b["interval"][0] == 0.0 and b["interval"][1] >= 0.5 and b["verdict"] == "tied"  # door:3 left out: 0
    assert not episodes["resample_objects"] and both["resample_objects"]
    assert "resamples of the objects and of each one's episodes" in "\n".join(comparison_table(both))
    assert "resamples of each object's episodes" in "\n".join(comparison_table(episodes))


def test_compare_methods_says_what_is_missing():
    res = _result({"actaim2": [[0.5]], "grasp": [[0.0]]})
    with pytest.raises(KeyError, match="no method 'vqvae'"):
        compare_methods(res, "vqvae")
    with pytest.raises(KeyError, match="no objects"):
        compare_methods(res, objects=["faucet:0"])
    del res["objects"]["door:1"]["grasp"]["deltas"]
    with pytest.raises(ValueError, match="no episodes"):
        compare_methods(res)


def _obs(B=2, V=3, S=16):
    cams = {keys.RGB: torch.randint(0, 255, (B, V, S, S, 3), dtype=torch.uint8),
            keys.DEPTH: torch.full((B, V, S, S, 1), 800, dtype=torch.int16),
            keys.INTRINSICS: torch.tensor([[S, 0, S / 2], [0, S, S / 2], [0, 0, 1.0]]).expand(B, V, 3, 3).clone(),
            keys.CAM2WORLD: torch.eye(4).expand(B, V, 4, 4).clone()}
    td = TensorDict(cams, [B])
    td.set(keys.OBS_INIT, TensorDict(cams, [B]).clone())
    td.set(keys.STAGE, torch.zeros(B, dtype=torch.long))
    td.set(keys.CLUSTER, torch.tensor([0, 1]))
    return td


def test_policy_keeps_one_embedding_per_episode_and_writes_a_keypose():
    from actaim2.modules.action_predictor import ActionPredictor, ActionPredictorConfig
    from actaim2.modules.encoders import MultiViewEncoder, PixelEncoder
    from actaim2.modules.policy import ActAIM2Policy
    from actaim2.modules.vqvae import VQVAEConfig, VQVAEModeSelector

    enc = MultiViewEncoder(PixelEncoder(size=4))
    V, D = 3, 4 * 4 * 4
    ms = VQVAEModeSelector(VQVAEConfig(num_views=V, obs_dim=D, embedding_dim=D, num_clusters=2, hidden=16))
    ap = ActionPredictor(ActionPredictorConfig(image_size=16, patch_size=8, embedding_dim=V * D, dim=16,
                                               view_layers=1, joint_layers=1, cond_layers=1))
    policy = ActAIM2Policy(ap, enc, ms, sample=True, num_points=256)
    td = policy(_obs())
    assert td[keys.ACTION].shape == (2, 8) and td[keys.GENERATED_EMBEDDING].shape == (2, V, D)
    first = td[keys.GENERATED_EMBEDDING].clone()
    td.set(keys.STAGE, torch.ones(2, dtype=torch.long))
    assert torch.equal(policy(td)[keys.GENERATED_EMBEDDING], first)  # sampled once, kept for the episode
    td.set(keys.STAGE, torch.zeros(2, dtype=torch.long))
    assert not torch.equal(policy(td)[keys.GENERATED_EMBEDDING], first)  # a new episode draws anew
    blind_policy = ActAIM2Policy(ap, enc, None, num_points=256)
    obs = _obs()
    blind = blind_policy(obs.clone())
    assert (blind[keys.GENERATED_EMBEDDING] == 0).all()
    # the key pose is the predictor's, decoded as it is: at stage 0 from O_init's views, after from the cameras now
    obs.set(keys.RGB, torch.randint(0, 255, obs.get(keys.RGB).shape, dtype=torch.uint8))
    for stage, render in ((0, blind_policy.views_init), (2, blind_policy.views_now)):
        td = obs.clone().set(keys.STAGE, torch.full((2,), stage, dtype=torch.long))
        want = ap.predict_keypose(TensorDict({
            keys.ORTHO_VIEWS: render(td.clone()).get(keys.ORTHO_VIEWS), keys.TASK_EMBEDDING: torch.zeros(2, V * D),
            keys.STAGE: torch.full((2,), stage, dtype=torch.long)}, [2]))
        assert torch.equal(blind_policy(td)[keys.ACTION], want)
    with pytest.raises(KeyError, match="stepwise KeyPoseEnv"):
        policy(TensorDict({}, [1]))


def test_the_policy_renders_its_views_from_as_many_points_as_its_predictor_was_trained_on():
    from actaim2.modules.action_predictor import ActionPredictor, ActionPredictorConfig
    from actaim2.modules.encoders import MultiViewEncoder, PixelEncoder
    from actaim2.modules.policy import ActAIM2Policy

    enc = MultiViewEncoder(PixelEncoder(size=4))
    ap = ActionPredictor(ActionPredictorConfig(image_size=16, patch_size=8, embedding_dim=3 * 64, dim=16,
                                               view_layers=1, joint_layers=1, cond_layers=1, view_points=300))
    policy = ActAIM2Policy(ap, enc, None)
    assert policy.views_now.num_points == policy.views_init.num_points == 300
    assert ActAIM2Policy(ap, enc, None, num_points=256).views_now.num_points == 256
    old = ActionPredictorConfig.from_dict({k: v for k, v in ap.config.to_dict().items() if k != "view_points"})
    assert old.view_points == 8192  # a checkpoint from before view_points: the points it was rendered from


@pytest.mark.slow
def test_pipeline_quick_run_writes_the_report(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "actaim2.cli", "pipeline", "--out", str(out), "--quick", "--objects",
           "storage_furniture:2", "--heldout", "--set", "action_predictor_view_size=32",
           "--set", "action_predictor_view_points=4096", "--set", "action_predictor_candidates=2", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    report = (out / "report.md").read_text()
    for method in ("actaim2", "vqvae", "ap_no_mode", "random", "grasp"):
        assert f"| {method} |" in report
    for fig in ("tsne.png", "heatmaps.png", "methods.png", "clusters.gif"):
        assert (out / fig).stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    cat = summary["evaluation"]["train"]["categories"]["storage_furniture"]
    assert set(cat) == {"actaim2", "vqvae", "ap_no_mode", "random", "grasp"}
    for r in cat.values():
        assert 0.0 <= r["ssr"] <= 1.0 and 0 <= r["modes_found"] <= r["modes_total"]
        assert r["ssr_ci"][0] <= r["ssr"] <= r["ssr_ci"][1] and r["n"] == 2  # --quick: K = 2, 1 sample
    assert "K = 2 clusters" in report and "(2) in all" in report
    for name in ("action_predictor.pt", "action_predictor_no_mode.pt"):  # both trained on the views asked for
        saved = torch.load(out / name, weights_only=False)["config"]
        assert (saved["image_size"], saved["patch_size"], saved["view_points"]) == (32, 4, 4096)
        # two trainings of each, and the one the visual filter passed most often is the run's
        chosen = summary["action_predictor_selection"][name[:-3]]
        paths = [str(out / name.replace(".pt", f".candidate{i}.pt")) for i in range(2)]
        assert [c["path"] for c in chosen["candidates"]] == paths and chosen["chosen_path"] == paths[chosen["chosen"]]
        assert (out / name).read_bytes() == Path(chosen["chosen_path"]).read_bytes()
        assert all(c["visual"]["n"] == 2 and 0 <= c["visual"]["ssr"] <= 1 for c in chosen["candidates"])
    assert "action_predictor: of 2 trainings" in report
    # the same choice again from the command line (the same draws), and installing it changes nothing
    sel = subprocess.run([sys.executable, "-m", "actaim2.cli", "evaluate", "select-predictor", "--run", str(out),
                          "--candidates", *(str(out / f"action_predictor.candidate{i}.pt") for i in range(2)),
                          "--camera-size", "64", "--install", "--json"], capture_output=True,
                         text=True, timeout=900)
    assert sel.returncode == 0, sel.stderr[-3000:]
    again = json.loads(sel.stdout.strip().splitlines()[-1])
    first = summary["action_predictor_selection"]["action_predictor"]
    assert again["chosen"] == first["chosen"] and again["installed"] == str(out / "action_predictor.pt")
    assert [c["visual"] for c in again["candidates"]] == [c["visual"] for c in first["candidates"]]
    # evaluate policy reuses the run's checkpoints, here for two of the methods
    ev = subprocess.run([sys.executable, "-m", "actaim2.cli", "evaluate", "policy", "--run", str(out), "--samples", "1",
                         "--camera-size", "64", "--methods", "actaim2", "grasp", "--visual", "--json"],
                        capture_output=True, text=True, timeout=900)
    assert ev.returncode == 0, ev.stderr[-3000:]
    got = json.loads(ev.stdout.strip().splitlines()[-1])
    assert set(got["categories"]["storage_furniture"]) == {"actaim2", "grasp"}
    assert set(got["comparison"]["baselines"]) == {"grasp"}
    assert len(got["objects"]["storage_furniture:2"]["grasp"]["deltas"]) == 2  # K = 2 episodes, one per cluster
    # --visual: the same episodes judged by the visual filter against the run's collection
    assert set(got["visual"]["overall"]) == {"actaim2", "grasp"}
    assert all(v["n"] == 2 and 0 <= v["ssr"] <= 1 for v in got["visual"]["overall"].values())
    assert summary["evaluation"]["train"]["comparison"]["method"] == "actaim2" and "against each baseline" in report

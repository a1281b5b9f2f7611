import json
import subprocess
import sys

import pytest

from actaim2.cli import main


def test_objects_list_json(capsys):
    assert main(["objects", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    cats = {}
    for r in rows:
        assert set(r) >= {"category", "index", "name", "joints"}
        for j in r["joints"]:
            assert set(j) >= {"name", "type", "lower", "upper"} and j["lower"] < j["upper"]
        cats.setdefault(r["category"], []).append(r["index"])
    assert len(cats) == 6 and all(len(v) >= 8 for v in cats.values())


def test_doctor_json_reports_a_render_device():
    out = subprocess.run([sys.executable, "-m", "actaim2.cli", "doctor", "--json"], capture_output=True, text=True)
    rep = json.loads(out.stdout)
    assert rep["render_device"] is not None, rep["problems"]
    assert rep["render_device"]["kind"] in ("cpu", "gpu")
    assert rep["versions"]["torchrl"] and rep["versions"]["mani-skill"]
    assert rep["sim_backends"]["physx_cpu"] is True
    assert out.returncode == 0


def test_evaluate_merge_pools_results_and_pipeline_summaries(tmp_path, capsys):
    def result(deltas):
        from actaim2.evaluation.closed_loop import mode_metrics

        return {"objects": {"door:0": {n: {**mode_metrics(d), "deltas": d} for n, d in deltas.items()}},
                "gt_threshold": 0.3}

    modes = [[0.5], [-0.5]] * 8
    (tmp_path / "a.json").write_text(json.dumps(result({"actaim2": modes, "grasp": [[0.5]] * 16})))
    (tmp_path / "summary.json").write_text(json.dumps({"evaluation": {"train": result({"actaim2": modes,
                                                                                       "grasp": [[0.0]] * 16})}}))
    assert main(["evaluate", "merge", str(tmp_path / "a.json"), str(tmp_path / "summary.json"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["objects"]["door:0"]["grasp"]["n"] == 32 and res["objects"]["door:0"]["grasp"]["ssr"] == 0.5
    assert res["comparison"]["baselines"]["grasp"]["modes_found"]["difference"] == 1.0
    assert main(["evaluate", "merge", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "| actaim2 | 1.000" in out and "modes found in" not in out  # no budget said, none kept
    fig = tmp_path / "methods.png"
    assert main(["evaluate", "merge", str(tmp_path / "a.json"), "--budget", "2", "--figure", str(fig)]) == 0
    out = capsys.readouterr().out
    assert "modes found in 2 episodes |" in out and fig.stat().st_size > 0
    assert "| actaim2 | 1.000 (0.81-1.00) | 16 | 2.00 | 2.00 | 1.000 | 1.53 |" in out  # 2 of 16: 1 + 8/15
    with pytest.raises(SystemExit):
        main(["evaluate", "merge", str(tmp_path / "a.json"), "--budget", "0"])
    with pytest.raises(SystemExit, match="no 'heldout' evaluation"):
        main(["evaluate", "merge", str(tmp_path / "summary.json"), "--split", "heldout"])
    with pytest.raises(SystemExit, match="cannot read"):
        main(["evaluate", "merge", str(tmp_path / "missing.json")])
    assert main(["evaluate", "merge", str(tmp_path / "a.json"), str(tmp_path / "summary.json"), "--runs", "a", "b",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert sorted(res["objects"]) == ["door:0@a", "door:0@b"] and res["objects"]["door:0@b"]["grasp"]["ssr"] == 0.0
    assert not res["comparison"]["resample_objects"]
    assert main(["evaluate", "merge", str(tmp_path / "a.json"), str(tmp_path / "summary.json"), "--runs", "a", "b",
                 "--resample-objects", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["comparison"]["resample_objects"]
    with pytest.raises(SystemExit, match="1 run names for 2 results"):
        main(["evaluate", "merge", str(tmp_path / "a.json"), str(tmp_path / "summary.json"), "--runs", "a"])


@pytest.mark.slow
def test_objects_render_writes_views_and_contact_sheet(tmp_path, capsys):
    assert main(["objects", "render", "switch", "1", "--out", str(tmp_path), "--width", "64", "--height", "64"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res["images"]) == 5
    from PIL import Image

    for p in res["images"]:
        assert Image.open(p).size == (64, 64)
    assert Image.open(res["contact_sheet"]).size[0] > 5 * 64


def test_cli_category_names_match_the_objects():
    from actaim2.cli import CATEGORY_NAMES
    from actaim2.envs.objects import CATEGORIES

    assert tuple(CATEGORY_NAMES) == tuple(CATEGORIES)


def test_cli_part_measures_match_the_library():
    from actaim2.cli import PART_MEASURE_CHOICES
    from actaim2.collectors.success import PART_MEASURES

    assert set(PART_MEASURE_CHOICES) == set(PART_MEASURES)


def test_cli_reach_matches_the_library_and_zero_turns_it_off():
    from actaim2.cli import REACH, _pipeline_config, build_parser
    from actaim2.collectors.iterative import CollectionConfig
    from actaim2.pipeline import PipelineConfig
    from actaim2.robot import REACH as LIBRARY_REACH

    assert REACH == LIBRARY_REACH == CollectionConfig().reach == PipelineConfig().reach
    parser = build_parser()
    assert parser.parse_args(["collect", "--objects", "faucet:0", "--out", "x"]).reach == REACH
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).reach == REACH
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--reach", "0"])).reach is None
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--reach", "0.7"])).reach == 0.7


def test_evaluate_policy_on_a_run_without_a_summary_asks_for_the_objects(tmp_path):
    with pytest.raises(SystemExit, match="summary.json not found.*--objects"):
        main(["evaluate", "policy", "--run", str(tmp_path)])


def test_cli_evaluate_policy_methods_match_the_library():
    from actaim2.cli import METHODS as CLI_METHODS
    from actaim2.cli import build_parser
    from actaim2.pipeline import METHODS

    assert CLI_METHODS == METHODS
    parser = build_parser()
    args = parser.parse_args(["evaluate", "policy", "--run", "r", "--methods", "actaim2", "grasp"])
    assert args.methods == ["actaim2", "grasp"]
    assert parser.parse_args(["evaluate", "policy", "--run", "r"]).methods is None  # all of them
    with pytest.raises(SystemExit):
        parser.parse_args(["evaluate", "policy", "--run", "r", "--methods", "oracle"])


def test_cli_grasp_proposers_match_the_library():
    from actaim2.cli import GRASP_PROPOSERS as CLI_PROPOSERS
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.collectors.iterative import GRASP_PROPOSERS, CollectionConfig
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    action = next(a for a in parser._subparsers._group_actions[0].choices["collect"]._actions
                  if a.dest == "grasp_proposer")
    assert tuple(action.choices) == CLI_PROPOSERS == GRASP_PROPOSERS
    assert parser.parse_args(["collect", "--objects", "faucet:0", "--out", "x"]).grasp_proposer == \
        CollectionConfig().grasp_proposer == "antipodal"
    assert PipelineConfig().grasp_proposer == "antipodal"
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--grasp-proposer", "contact_graspnet"])
                            ).grasp_proposer == "contact_graspnet"


def test_cli_mode_selector_coverage_reaches_the_library():
    import inspect

    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.modules.mode_selector import train_mode_selector
    from actaim2.objectives import ModeSelectorLoss
    from actaim2.pipeline import PipelineConfig

    defaults = inspect.signature(train_mode_selector).parameters
    loss_defaults = inspect.signature(ModeSelectorLoss).parameters
    parser = build_parser()
    args = parser.parse_args(["train", "mode-selector", "--dataset", "d", "--out", "o"])
    assert args.coverage_weight == defaults["coverage_weight"].default == loss_defaults["coverage_weight"].default \
        == PipelineConfig().mode_selector_coverage == 1.0
    assert args.coverage == defaults["coverage"].default == loss_defaults["coverage"].default == "balanced"
    assert parser.parse_args(["train", "mode-selector", "--dataset", "d", "--out", "o", "--coverage", "nearest"]
                             ).coverage == "nearest"
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).mode_selector_coverage == 1.0
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--mode-selector-coverage", "0"])
                            ).mode_selector_coverage == 0.0
    # the coverage term's anchor and the observation noise, with the library's defaults and names
    from actaim2.cli import COVERAGE_ANCHORS as CLI_ANCHORS
    from actaim2.objectives.gmvae import COVERAGE_ANCHORS

    assert CLI_ANCHORS == COVERAGE_ANCHORS
    assert args.coverage_anchor == defaults["coverage_anchor"].default == loss_defaults["coverage_anchor"].default \
        == PipelineConfig().mode_selector_coverage_anchor == "scene"
    assert args.obs_noise == defaults["obs_noise"].default == loss_defaults["obs_noise"].default \
        == PipelineConfig().mode_selector_obs_noise == 0.0
    cfg = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--mode-selector-coverage-anchor", "global",
                                              "--mode-selector-obs-noise", "0.5"]))
    assert (cfg.mode_selector_coverage_anchor, cfg.mode_selector_obs_noise) == ("global", 0.5)
    for bad in (["--mode-selector-coverage-anchor", "everyone"], ["--mode-selector-obs-noise", "-1"],
                ["--mode-selector-obs-noise", "nan"], ["--mode-selector-decoder", "lstm"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["pipeline", "--out", "x", *bad])
    # the decoder, named as the library names them
    from actaim2.cli import DECODERS as CLI_DECODERS
    from actaim2.modules.mode_selector import DECODERS, ModeSelectorConfig

    assert CLI_DECODERS == DECODERS
    assert args.decoder == ModeSelectorConfig().decoder == PipelineConfig().mode_selector_decoder
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--mode-selector-decoder", "spatial"])
                            ).mode_selector_decoder == "spatial"
    # the cluster prior's latent y: on by default, as the model's own default
    assert _pipeline_config(args_default := parser.parse_args(["pipeline", "--out", "x"])).mode_selector_prior_latent \
        is PipelineConfig().mode_selector_prior_latent is ModeSelectorConfig().prior_latent is True
    assert args_default.mode_selector_prior_latent is None
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--no-mode-selector-prior-latent"])
                            ).mode_selector_prior_latent is False


def test_cli_large_preset_sets_the_sizes_and_the_options_override_them():
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    demo, large = PipelineConfig(), _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--large"]))
    assert large == PipelineConfig.large()
    assert (large.per_object, large.max_rounds, large.action_predictor_steps, large.samples) == (64, 12, 3000, 6)
    assert large.per_object > demo.per_object and large.max_rounds * large.round_size > 48
    assert large.objects == demo.objects and large.mode_selector_steps == demo.mode_selector_steps
    tuned = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--large", "--samples", "2", "--heldout"]))
    assert (tuned.samples, tuned.heldout, tuned.per_object) == (2, [], 64)
    # the models learn from each visual way's fuller moves there (0 keeps every success the filter passed)
    assert (demo.min_share, large.min_share) == (None, 0.8)
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--large", "--min-share", "0"])).min_share == 0
    assert PipelineConfig.large(seed=3).seed == 3
    with pytest.raises(SystemExit):  # one size at a time
        parser.parse_args(["pipeline", "--out", "x", "--large", "--quick"])


def test_cli_categories_preset_trains_on_one_two_or_four_instances_and_holds_out_another_of_every_category():
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.envs.objects import CATEGORIES, list_procedural
    from actaim2.pipeline import (
        CATEGORY_HELDOUT_SECOND,
        CATEGORY_OBJECTS_MORE,
        CATEGORY_OBJECTS_SECOND,
        PipelineConfig,
    )

    parser = build_parser()
    cfg = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories"]))
    assert cfg == PipelineConfig.categories()
    instances = {f"{c}:{i}" for c, i in list_procedural()}
    for split in (cfg.objects, cfg.heldout):
        assert sorted(o.split(":")[0] for o in split) == sorted(CATEGORIES)  # each category once
        assert set(split) <= instances
    assert not set(cfg.objects) & set(cfg.heldout)
    assert (cfg.per_object, cfg.samples, cfg.min_share, cfg.action_predictor_shift) == (32, 3, 0.8, 2)
    # three trainings of each action predictor, the visual filter's choice kept; the demo trains one
    assert (cfg.action_predictor_candidates, cfg.selection_samples) == (3, 1)
    assert PipelineConfig().action_predictor_candidates == PipelineConfig.large().action_predictor_candidates == 1
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories",
                                               "--action-predictor-candidates", "1"])).action_predictor_candidates == 1
    # the demo's own objects and sizes are left alone; the other options still override the preset's
    assert PipelineConfig().objects == ["storage_furniture:2", "storage_furniture:3", "faucet:1"]
    tuned = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories", "--samples", "1"]))
    assert (tuned.samples, tuned.objects) == (1, cfg.objects)
    with pytest.raises(SystemExit):
        parser.parse_args(["pipeline", "--out", "x", "--categories", "--large"])
    # two training instances of each category, the same held-out ones
    two = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories", "2"]))
    assert two == PipelineConfig.categories(2) and two.heldout == cfg.heldout
    assert sorted(o.split(":")[0] for o in two.objects) == sorted(2 * list(CATEGORIES))
    assert len(set(two.objects)) == 12 and set(two.objects) <= instances and set(cfg.objects) < set(two.objects)
    assert not set(two.objects) & set(two.heldout)
    for spec in CATEGORY_OBJECTS_SECOND:  # each category's lowest-numbered instance not used above
        cat, idx = spec.split(":")
        used = {int(o.split(":")[1]) for o in (*cfg.objects, *cfg.heldout) if o.split(":")[0] == cat}
        assert int(idx) == min(i for c, i in list_procedural([cat]) if i not in used)
    for spec in CATEGORY_HELDOUT_SECOND:  # and the lowest-numbered one left after the second training instance
        cat, idx = spec.split(":")
        used = {int(o.split(":")[1]) for o in (*two.objects, *two.heldout) if o.split(":")[0] == cat}
        assert int(idx) == min(i for c, i in list_procedural([cat]) if i not in used)
    assert (two.per_object, two.samples, two.min_share, two.action_predictor_shift) == (32, 3, 0.8, 2)
    unmoved = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories", "2",
                                                  "--action-predictor-shift", "0"]))
    assert unmoved.action_predictor_shift == 0
    # four: the two's and each category's two lowest-numbered instances in none of the tuples above
    four = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories", "4"]))
    assert four == PipelineConfig.categories(4) and four.heldout == cfg.heldout
    assert sorted(o.split(":")[0] for o in four.objects) == sorted(4 * list(CATEGORIES))
    assert len(set(four.objects)) == 24 and set(four.objects) <= instances and set(two.objects) < set(four.objects)
    assert not set(four.objects) & {*four.heldout, *CATEGORY_HELDOUT_SECOND}
    for cat in CATEGORIES:
        used = {int(o.split(":")[1]) for o in (*two.objects, *two.heldout, *CATEGORY_HELDOUT_SECOND)
                if o.split(":")[0] == cat}
        more = sorted(int(o.split(":")[1]) for o in CATEGORY_OBJECTS_MORE if o.split(":")[0] == cat)
        assert more == sorted(i for c, i in list_procedural([cat]) if i not in used)[:2]
    assert (four.per_object, four.samples, four.action_predictor_embedding_pool) == (32, 3, 4)
    for bad in (0, 3, 5, True):
        with pytest.raises(ValueError, match="1 or 2 or 4 instances of each category"):
            PipelineConfig.categories(bad)
    with pytest.raises(SystemExit):
        parser.parse_args(["pipeline", "--out", "x", "--categories", "3"])


def test_cli_surface_stages_parse_to_stage_indices_and_refuse_others(capsys):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    assert PipelineConfig().surface_stages == ()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--surface-stages", "2,1"])).surface_stages \
        == (1, 2)
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--surface-stages", "none"])).surface_stages \
        == ()
    assert parser.parse_args(["evaluate", "policy", "--run", "x"]).surface_stages is None  # the run's own
    assert parser.parse_args(["evaluate", "policy", "--run", "x", "--surface-stages", "1"]).surface_stages == (1,)
    for bad in ("4", "1,x"):
        with pytest.raises(SystemExit):
            parser.parse_args(["evaluate", "policy", "--run", "x", "--surface-stages", bad])
        assert "--surface-stages takes stage indices 0-3" in capsys.readouterr().err


def test_evaluate_policy_reads_no_summary_when_told_the_objects_and_the_decoding(tmp_path):
    from actaim2.cli import main

    (tmp_path / "summary.json").write_text('{"config": {"surface_')  # cut short: reading it would fail
    told = {"--surface-stages": "none", "--surface": "cloud", "--approach-distance": "none",
            "--no-move-along-approach": None}

    def argv(leave_out=None):
        out = ["evaluate", "policy", "--run", str(tmp_path), "--objects", "faucet:1"]
        for flag, value in told.items():
            if flag != leave_out:
                out += [flag] if value is None else [flag, value]
        return out

    with pytest.raises(SystemExit, match="lacks"):  # it goes on to the checkpoints, which are not there
        main(argv())
    for flag in told:  # wanting any one of the run's own, it reads the summary
        with pytest.raises(ValueError, match="not a pipeline summary"):
            main(argv(leave_out=flag))


def test_cli_approach_distance_and_move_along_approach_default_to_the_runs_own(tmp_path, capsys):
    import json
    from types import SimpleNamespace

    from actaim2.cli import _pipeline_config, build_parser, run_decoding
    from actaim2.pipeline import DECODING_OPTIONS, PipelineConfig, decoding_options

    parser = build_parser()
    assert PipelineConfig().approach_distance is None and PipelineConfig().move_along_approach is False
    cfg = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--approach-distance", "0.1",
                                              "--move-along-approach"]))
    assert cfg.approach_distance == 0.1 and cfg.move_along_approach is True
    assert set(decoding_options(cfg)) == set(DECODING_OPTIONS) and decoding_options(cfg)["approach_distance"] == 0.1
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--approach-distance", "0"])) \
        .approach_distance is None
    args = parser.parse_args(["evaluate", "policy", "--run", str(tmp_path)])
    assert args.approach_distance is None and args.move_along_approach is None  # the run's own
    want = {"move_gain": 1.0, "surface_stages": (), "surface": "cloud", "approach_distance": None,
            "move_along_approach": False}
    assert run_decoding(args, tmp_path) == want  # no summary: the policies' defaults
    (tmp_path / "summary.json").write_text(json.dumps({"config": {
        "surface_stages": [1, 2], "surface": "handles", "approach_distance": 0.1, "move_along_approach": True}}))
    assert run_decoding(args, tmp_path) == {"move_gain": 1.0, "surface_stages": (1, 2), "surface": "handles",
                                            "approach_distance": 0.1, "move_along_approach": True}
    told = parser.parse_args(["evaluate", "select-predictor", "--run", str(tmp_path), "--candidates", "a.pt",
                              "--approach-distance", "none", "--no-move-along-approach"])
    got = run_decoding(told, tmp_path)
    assert got["approach_distance"] is None and got["move_along_approach"] is False and got["surface"] == "handles"
    given = SimpleNamespace(move_gain=1.3, surface_stages=(), surface="cloud", approach_distance=0.05,
                            move_along_approach=False)
    (tmp_path / "summary.json").write_text("[")  # all told: the summary is not read
    assert run_decoding(given, tmp_path) == {**want, "move_gain": 1.3, "approach_distance": 0.05}
    for bad in ("-0.1", "inf", "far"):
        with pytest.raises(SystemExit):
            parser.parse_args(["evaluate", "policy", "--run", "x", "--approach-distance", bad])
        assert "--approach-distance" in capsys.readouterr().err
    from actaim2.pipeline import run_pipeline

    with pytest.raises(ValueError, match="approach_distance must be a positive number"):  # before any collection
        run_pipeline(tmp_path / "run", PipelineConfig(approach_distance=-0.1))
    assert not (tmp_path / "run").exists()


def test_cli_surface_names_the_policies_point_sets_and_takes_the_runs_own_by_default(tmp_path, capsys):
    import json

    from actaim2.cli import SURFACE_CHOICES, _pipeline_config, build_parser, run_surface
    from actaim2.modules.policy import SURFACES
    from actaim2.pipeline import PipelineConfig

    assert SURFACE_CHOICES == SURFACES  # the parser's copy, made without importing torch
    parser = build_parser()
    assert PipelineConfig().surface == "cloud"
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).surface == "cloud"
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--surface", "handles"])).surface == "handles"
    assert parser.parse_args(["evaluate", "policy", "--run", "x"]).surface is None  # the run's own
    assert parser.parse_args(["evaluate", "select-predictor", "--run", "x", "--candidates", "a.pt",
                              "--surface", "handles"]).surface == "handles"
    with pytest.raises(SystemExit):
        parser.parse_args(["evaluate", "policy", "--run", "x", "--surface", "handle"])
    assert "invalid choice: 'handle'" in capsys.readouterr().err
    assert run_surface(tmp_path) == "cloud"  # no summary
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"surface_stages": [1, 2]}}))
    assert run_surface(tmp_path) == "cloud"  # a run from before the option
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"surface_stages": [1, 2], "surface": "handles"}}))
    assert run_surface(tmp_path) == "handles"
    assert run_surface(tmp_path / "elsewhere", summary={"config": {"surface": "handles"}}) == "handles"


def test_evaluate_policy_takes_the_runs_own_surface_stages_from_its_summary(tmp_path):
    import json

    from actaim2.cli import run_surface_stages

    assert run_surface_stages(tmp_path) == ()  # no summary
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"move_gain": 1.0}}))
    assert run_surface_stages(tmp_path) == ()  # a run from before the option
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"surface_stages": [1, 2]}}))
    assert run_surface_stages(tmp_path) == (1, 2)
    # a summary already read is not read again
    assert run_surface_stages(tmp_path / "elsewhere", summary={"config": {"surface_stages": [3]}}) == (3,)
    # a summary cut short, or not a summary at all, is named (run_summary, which every reader shares)
    (tmp_path / "summary.json").write_text('{"config": {"surface_')
    with pytest.raises(ValueError, match=r"summary.json is not a pipeline summary: not JSON"):
        run_surface_stages(tmp_path)
    (tmp_path / "summary.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"summary.json is not a pipeline summary: a JSON list, not an object"):
        run_surface_stages(tmp_path)


def test_cli_move_gain_defaults_to_the_predictors_poses_and_refuses_a_non_positive_one(capsys):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    assert PipelineConfig().move_gain == PipelineConfig.large().move_gain == 1.0
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--move-gain", "1.3"])).move_gain == 1.3
    assert parser.parse_args(["evaluate", "policy", "--run", "x"]).move_gain == 1.0
    assert parser.parse_args(["evaluate", "policy", "--run", "x", "--move-gain", "1.5"]).move_gain == 1.5
    for bad in ("0", "-1", "nan", "inf", "long"):
        with pytest.raises(SystemExit):
            parser.parse_args(["evaluate", "policy", "--run", "x", "--move-gain", bad])
    assert "--move-gain" in capsys.readouterr().err


def test_cli_action_predictor_shift_defaults_to_the_presets_and_refuses_a_negative_one(capsys):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    assert PipelineConfig().action_predictor_shift == PipelineConfig.large().action_predictor_shift == 0
    assert PipelineConfig.categories(2).action_predictor_shift == 2
    args = ["pipeline", "--out", "x", "--categories", "2", "--action-predictor-shift", "4"]
    assert _pipeline_config(parser.parse_args(args)).action_predictor_shift == 4
    for bad in ("-1", "1.5", "far"):
        with pytest.raises(SystemExit):
            parser.parse_args(["pipeline", "--out", "x", "--action-predictor-shift", bad])
    assert "--action-predictor-shift" in capsys.readouterr().err


def test_pipeline_refuses_a_min_share_out_of_range_before_collecting(tmp_path):
    from actaim2.pipeline import PipelineConfig, run_pipeline

    with pytest.raises(ValueError, match="min_share is a share"):
        run_pipeline(tmp_path / "run", PipelineConfig(min_share=1.5))
    with pytest.raises(ValueError, match="min_way_share is a share"):
        run_pipeline(tmp_path / "run", PipelineConfig(min_way_share=-0.1))
    with pytest.raises(ValueError, match="action_predictor_view_size must be a positive multiple of 8"):
        run_pipeline(tmp_path / "run", PipelineConfig(action_predictor_view_size=100))
    with pytest.raises(ValueError, match="coverage_anchor is one of"):
        run_pipeline(tmp_path / "run", PipelineConfig(mode_selector_coverage_anchor="everyone"))
    with pytest.raises(ValueError, match="mode_selector_obs_noise must be"):
        run_pipeline(tmp_path / "run", PipelineConfig(mode_selector_obs_noise=-1.0))
    with pytest.raises(ValueError, match="mode_selector_decoder 'lstm': choose one of"):
        run_pipeline(tmp_path / "run", PipelineConfig(mode_selector_decoder="lstm"))
    with pytest.raises(ValueError, match="surface_stages must be stage indices"):
        run_pipeline(tmp_path / "run", PipelineConfig(surface_stages=(5,)))
    with pytest.raises(ValueError, match="surface must be one of"):
        run_pipeline(tmp_path / "run", PipelineConfig(surface="grasps", surface_stages=(1, 2)))
    with pytest.raises(ValueError, match="surface='handles' chooses the positions of the surface_stages"):
        run_pipeline(tmp_path / "run", PipelineConfig(surface="handles"))
    assert not (tmp_path / "run").exists()


def test_cli_action_predictor_views_reach_the_pipeline_and_bad_sizes_are_refused(capsys):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.modules.action_predictor import ActionPredictorConfig
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    default = _pipeline_config(parser.parse_args(["pipeline", "--out", "x"]))
    assert (default.action_predictor_view_size, default.action_predictor_view_points) == \
        (PipelineConfig().action_predictor_view_size, PipelineConfig().action_predictor_view_points) == \
        (ActionPredictorConfig().image_size, ActionPredictorConfig().view_points) == (64, 8192)
    cfg = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories", "2",
                                              "--action-predictor-view-size", "96",
                                              "--action-predictor-view-points", "16384"]))
    assert (cfg.action_predictor_view_size, cfg.action_predictor_view_points) == (96, 16384)
    for option, bad in (("--action-predictor-view-size", "100"), ("--action-predictor-view-size", "0"),
                        ("--action-predictor-view-size", "6.5"), ("--action-predictor-view-points", "0")):
        with pytest.raises(SystemExit):
            parser.parse_args(["pipeline", "--out", "x", option, bad])
        assert option in capsys.readouterr().err


def test_cli_min_way_share_reaches_the_pipeline_and_every_way_is_kept_by_default():
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).min_way_share is None
    assert PipelineConfig.large().min_way_share is PipelineConfig.categories().min_way_share is None
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--min-way-share", "0.1"])).min_way_share == 0.1
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--large", "--min-way-share", "0.1"])
                            ).min_way_share == 0.1


def test_cli_balance_ways_reach_the_pipeline_and_a_wrong_one_is_refused_before_collecting(tmp_path):
    import inspect

    from actaim2.cli import BALANCE_WAYS as CLI_WAYS
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.collectors.training_data import (
        BALANCE_WAYS,
        mode_selector_data,
        visual_mode_weights,
    )
    from actaim2.pipeline import PipelineConfig, run_pipeline

    parser = build_parser()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).balance_ways == "visual" \
        == PipelineConfig.large().balance_ways == inspect.signature(visual_mode_weights).parameters["ways"].default \
        == inspect.signature(mode_selector_data).parameters["ways"].default == BALANCE_WAYS[0]
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--balance-ways", "embedding"])
                            ).balance_ways == "embedding"
    choices = next(a for a in parser._subparsers._group_actions[0].choices["pipeline"]._actions
                   if a.dest == "balance_ways").choices
    assert tuple(choices) == CLI_WAYS == BALANCE_WAYS
    with pytest.raises(ValueError, match="balance_ways is one of"):
        run_pipeline(tmp_path / "run", PipelineConfig(balance_ways="parts"))
    assert not (tmp_path / "run").exists()


def test_cli_spatial_mode_selector_needs_pixel_features(tmp_path):
    import torch
    from tensordict import TensorDict

    TensorDict({"obs_features": torch.randn(4, 3, 8), "task_embedding": torch.randn(4, 3, 8)}, [4]).memmap(tmp_path / "d")
    with pytest.raises(SystemExit, match=r"--decoder spatial: 8 features are not a PixelEncoder's grid"):
        main(["train", "mode-selector", "--dataset", str(tmp_path / "d"), "--out", str(tmp_path / "ms.pt"),
              "--decoder", "spatial", "--steps", "2"])
    assert not (tmp_path / "ms.pt").exists()


def test_cli_action_predictor_candidates_reach_the_pipeline_and_select_predictor_refuses_bad_runs(tmp_path, capsys):
    from actaim2.cli import _pipeline_config, build_parser, main

    parser = build_parser()
    cfg = _pipeline_config(parser.parse_args(["pipeline", "--out", "x"]))
    assert (cfg.action_predictor_candidates, cfg.selection_samples) == (1, 1)  # one training, no choice
    cfg = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--action-predictor-candidates", "3",
                                              "--selection-samples", "2"]))
    assert (cfg.action_predictor_candidates, cfg.selection_samples) == (3, 2)
    with pytest.raises(SystemExit):
        parser.parse_args(["pipeline", "--out", "x", "--action-predictor-candidates", "0"])
    assert "--action-predictor-candidates: must be 1 or more trainings" in capsys.readouterr().err
    # a checkpoint that is not there, and a run with no dataset, are named
    ckpt = tmp_path / "a.pt"
    with pytest.raises(SystemExit, match=r"no checkpoint at \['.*a\.pt'\]"):
        main(["evaluate", "select-predictor", "--run", str(tmp_path), "--candidates", str(ckpt)])
    ckpt.write_bytes(b"")
    with pytest.raises(SystemExit, match="summary.json not found: name the objects"):
        main(["evaluate", "select-predictor", "--run", str(tmp_path), "--candidates", str(ckpt)])
    with pytest.raises(SystemExit, match="is not the run's dataset"):
        main(["evaluate", "select-predictor", "--run", str(tmp_path), "--candidates", str(ckpt),
              "--objects", "door:0"])


def test_cli_action_predictor_workspace_reaches_the_pipeline_and_a_bad_one_is_named(tmp_path):
    from actaim2.cli import WORKSPACES as CLI_WORKSPACES
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import WORKSPACES, PipelineConfig, run_pipeline

    assert CLI_WORKSPACES == WORKSPACES
    parser = build_parser()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).action_predictor_workspace \
        == PipelineConfig().action_predictor_workspace == "fixed"
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--action-predictor-workspace", "data"])
                            ).action_predictor_workspace == "data"
    with pytest.raises(SystemExit):
        parser.parse_args(["pipeline", "--out", "x", "--action-predictor-workspace", "everywhere"])
    # named before any collection starts
    with pytest.raises(ValueError, match=r"action_predictor_workspace must be one of \('fixed', 'data'\)"):
        run_pipeline(tmp_path / "run", PipelineConfig(action_predictor_workspace="everywhere"))
    assert not (tmp_path / "run" / "data").exists()


def test_cli_action_predictor_generated_reaches_the_pipeline_and_is_off_by_default():
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).action_predictor_generated is False
    assert PipelineConfig().action_predictor_generated is PipelineConfig.large().action_predictor_generated is False
    on = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--action-predictor-generated"]))
    assert on.action_predictor_generated is True
    off = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories",
                                              "--no-action-predictor-generated"]))
    assert off.action_predictor_generated is False


def test_cli_action_predictor_scale_is_off_by_default_and_refuses_a_negative_one(capsys):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    assert PipelineConfig().action_predictor_scale == PipelineConfig.categories(2).action_predictor_scale == 0
    args = ["pipeline", "--out", "x", "--categories", "2", "--action-predictor-scale", "0.15"]
    assert _pipeline_config(parser.parse_args(args)).action_predictor_scale == 0.15
    for bad in ("-0.1", "inf", "big"):
        with pytest.raises(SystemExit):
            parser.parse_args(["pipeline", "--out", "x", "--action-predictor-scale", bad])
    assert "--action-predictor-scale" in capsys.readouterr().err
    with pytest.raises(ValueError, match="action_predictor_scale must be a finite number >= 0"):
        PipelineConfig(action_predictor_scale=-1)


def test_cli_action_predictor_stretch_is_off_by_default_takes_one_axis_or_three(capsys):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()
    assert PipelineConfig().action_predictor_stretch == PipelineConfig.categories(2).action_predictor_stretch \
        == (0.0, 0.0, 0.0)
    one = ["pipeline", "--out", "x", "--categories", "2", "--action-predictor-stretch", "0.4"]
    assert _pipeline_config(parser.parse_args(one)).action_predictor_stretch == (0.0, 0.0, 0.4)
    three = ["pipeline", "--out", "x", "--action-predictor-stretch", "0.1,0,0.3"]
    assert _pipeline_config(parser.parse_args(three)).action_predictor_stretch == (0.1, 0.0, 0.3)
    for bad in ("-0.1", "0.1,0.2", "inf", "big"):
        with pytest.raises(SystemExit):
            parser.parse_args(["pipeline", "--out", "x", "--action-predictor-stretch", bad])
        assert "--action-predictor-stretch" in capsys.readouterr().err
    assert PipelineConfig(action_predictor_stretch=0.2).action_predictor_stretch == (0.0, 0.0, 0.2)
    with pytest.raises(ValueError, match="PipelineConfig.action_predictor_stretch must be one number or three"):
        PipelineConfig(action_predictor_stretch=(0.1, -1, 0))


def test_cli_action_predictor_embedding_pool_round_trip_and_refusal_before_collection(tmp_path, capsys):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig, run_pipeline

    parser = build_parser()
    assert PipelineConfig().action_predictor_embedding_pool == PipelineConfig.large().action_predictor_embedding_pool == 0
    assert PipelineConfig.categories(2).action_predictor_embedding_pool == 4
    args = ["pipeline", "--out", "x", "--categories", "2", "--action-predictor-embedding-pool", "0"]
    assert _pipeline_config(parser.parse_args(args)).action_predictor_embedding_pool == 0
    args = ["pipeline", "--out", "x", "--action-predictor-embedding-pool", "8"]
    assert _pipeline_config(parser.parse_args(args)).action_predictor_embedding_pool == 8
    for bad in ("-1", "two"):
        with pytest.raises(SystemExit):
            parser.parse_args(["pipeline", "--out", "x", "--action-predictor-embedding-pool", bad])
    assert "--action-predictor-embedding-pool" in capsys.readouterr().err
    # the pixel encoder's 16 x 16 grid: 3 cells a side is refused before anything is collected
    with pytest.raises(ValueError, match="action_predictor_embedding_pool: embedding_pool 3 does not divide"):
        run_pipeline(tmp_path / "run", PipelineConfig(action_predictor_embedding_pool=3))
    assert not (tmp_path / "run").exists()


def test_the_report_says_how_the_policies_decoded_their_key_poses(tmp_path):
    from actaim2.pipeline import write_report

    def report(config):
        summary = {"objects": ["faucet:1"], "heldout": [], "dataset": {"by_sampler": {}}, "mode_selector": {},
                   "figures": {"tsne": "tsne.png", "heatmaps": "heatmaps.png", "methods": "methods.png"},
                   "config": config, "evaluation": {}, "timings": {}}
        write_report(tmp_path / "report.md", summary)
        return (tmp_path / "report.md").read_text()

    assert "surface_stages" not in report({})  # anywhere: nothing to say
    cloud = report({"surface_stages": [1, 2]})  # a run from before the option, or surface="cloud"
    assert "stages 1, 2 among the points of O_init's fused cloud" in cloud and "handle" not in cloud
    assert "stages 1, 2 among the points of the handle-like segments of O_init's fused cloud" in report(
        {"surface_stages": [1, 2], "surface": "handles"})
    # the initiation behind the reach and the move along the approach: said only when on
    plain = report({"approach_distance": None, "move_along_approach": False})
    assert "approach_distance" not in plain and "move_along_approach" not in plain
    both = report({"approach_distance": 0.1, "move_along_approach": True})
    assert "initiation pose 0.1 m behind the reaching pose" in both
    assert "last move along the gripper's approach axis" in both
    # the mode selector's prior: said only when it left out y
    assert "global latent y" not in report({"mode_selector_prior_latent": True})
    assert "did not read the global latent y: p(x | c, O)" in report({"mode_selector_prior_latent": False})


def test_cli_train_mode_selector_refuses_to_resume_under_another_config_naming_it(tmp_path):
    import torch

    from actaim2.modules.mode_selector import synthetic_modes

    data = tmp_path / "data"
    synthetic_modes(64, num_views=3, obs_dim=8, embedding_dim=8).memmap(data)
    args = ["train", "mode-selector", "--dataset", str(data), "--out", str(tmp_path / "ms.pt"), "--batch-size", "16",
            "--device", "cpu"]
    assert main(args + ["--steps", "4", "--clusters", "3"]) == 0
    with pytest.raises(SystemExit, match=r"actaim2: .*ms.pt: the checkpoint was trained with another model config "
                                         r"\(num_clusters=3, not 4\)"):
        main(args + ["--steps", "6", "--clusters", "4"])
    assert torch.load(tmp_path / "ms.pt", weights_only=False)["step"] == 4


def test_action_predictor_combine_ensembles_each_predictors_trainings_and_refuses_what_is_not_one(tmp_path):
    import torch

    from actaim2.cli import ACTION_PREDICTOR_COMBINES as CLI_COMBINES
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.modules.action_predictor import (
        ActionPredictor,
        ActionPredictorConfig,
        load_action_predictor,
        save_action_predictor,
        synthetic_keypose_data,
    )
    from actaim2.pipeline import (
        ACTION_PREDICTOR_COMBINES,
        PipelineConfig,
        _ensemble_action_predictors,
        candidate_path,
    )

    assert CLI_COMBINES == ACTION_PREDICTOR_COMBINES
    parser = build_parser()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories"])).action_predictor_combine \
        == PipelineConfig().action_predictor_combine == "select"
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--action-predictor-combine", "ensemble"])
                            ).action_predictor_combine == "ensemble"
    with pytest.raises(SystemExit):
        parser.parse_args(["pipeline", "--out", "x", "--action-predictor-combine", "vote"])
    with pytest.raises(ValueError, match=r"action_predictor_combine must be one of \('select', 'ensemble'\)"):
        PipelineConfig(action_predictor_combine="vote")
    cfg = ActionPredictorConfig(image_size=16, patch_size=8, embedding_dim=8, dim=16, view_layers=1, joint_layers=1,
                                cond_layers=1)
    data = synthetic_keypose_data(8, config=cfg, scenes=1)
    paths = (tmp_path / "action_predictor.pt", tmp_path / "action_predictor_no_mode.pt")
    for path in paths:
        for i in range(2):
            torch.manual_seed(i)
            model = ActionPredictor(cfg)
            model.set_rotation_vocabulary(data)
            save_action_predictor(model, candidate_path(path, i))
    got = _ensemble_action_predictors(2, paths)
    assert got["action_predictor"] == {"ensemble": 2, "members": ["action_predictor.candidate0.pt",
                                                                  "action_predictor.candidate1.pt"]}
    for path in paths:
        pair = load_action_predictor(path)
        want = ActionPredictor.ensemble([load_action_predictor(candidate_path(path, i)) for i in range(2)])
        assert pair.members == 2 and torch.equal(pair.predict_keypose(data), want.predict_keypose(data))
    before = paths[0].read_bytes()
    assert _ensemble_action_predictors(2, paths) == got and paths[0].read_bytes() == before  # a resumed run keeps it
    with pytest.raises(FileExistsError, match="is not the ensemble of 3 trainings \\(it has 2\\)"):
        _ensemble_action_predictors(3, paths)
    save_action_predictor(load_action_predictor(candidate_path(paths[0], 0)), paths[0])  # a chosen training
    with pytest.raises(FileExistsError, match="it has 1"):
        _ensemble_action_predictors(2, paths)
    # the same from the command line, for any trainings of one configuration
    out = tmp_path / "pair.pt"
    members = [str(candidate_path(paths[1], i)) for i in range(2)]
    assert main(["train", "ensemble", "--out", str(out), *members]) == 0
    assert torch.equal(load_action_predictor(out).predict_keypose(data), load_action_predictor(paths[1]).predict_keypose(data))
    with pytest.raises(SystemExit, match="pair.pt exists: move it away"):
        main(["train", "ensemble", "--out", str(out), *members])
    with pytest.raises(SystemExit, match="no checkpoint at .*nowhere.pt"):
        main(["train", "ensemble", "--out", str(tmp_path / "o.pt"), members[0], str(tmp_path / "nowhere.pt")])
    save_action_predictor(ActionPredictor(ActionPredictorConfig(**{**cfg.to_dict(), "dim": 32})), tmp_path / "wide.pt")
    with pytest.raises(SystemExit, match=r"configuration differs from the first's in \['dim'\]"):
        main(["train", "ensemble", "--out", str(tmp_path / "o.pt"), members[0], str(tmp_path / "wide.pt")])


def test_pipeline_encoder_is_chosen_checked_and_read_back_from_the_runs_data(tmp_path, monkeypatch):
    import json

    from actaim2.cli import ENCODERS as CLI_ENCODERS
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.modules.encoders import make_image_encoder
    from actaim2.pipeline import (
        ENCODERS,
        PipelineConfig,
        encoder_of_source,
        run_encoder,
        run_pipeline,
    )

    assert CLI_ENCODERS == ENCODERS
    parser = build_parser()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).encoder == "pixels" == PipelineConfig().encoder
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--encoder", "vgg19-random"])).encoder \
        == "vgg19-random"
    with pytest.raises(SystemExit):
        parser.parse_args(["pipeline", "--out", "x", "--encoder", "clip"])
    with pytest.raises(ValueError, match="unknown encoder 'clip'"):
        PipelineConfig(encoder="clip")
    # the spatial decoders need the pixel grid: refused before any collection, with the way out named
    with pytest.raises(ValueError, match="mode_selector_decoder='transformer'"):
        run_pipeline(tmp_path / "run", PipelineConfig(encoder="vgg19-random", mode_selector_decoder="spatial"))
    assert not (tmp_path / "run").exists()

    # each encoder's source names it again; a dataset from before encoders were recorded is the pixels'
    random_source = make_image_encoder("vgg19-random").source
    assert encoder_of_source(make_image_encoder("pixels").source) == "pixels"
    assert encoder_of_source(random_source) == "vgg19-random"
    assert encoder_of_source("imagenet:/w/vgg19.pth") == "vgg19"
    assert encoder_of_source(None) == "pixels"

    run = tmp_path / "r"
    (run / "data").mkdir(parents=True)
    assert run_encoder(run).image_encoder.source.startswith("pixels")  # no meta.json
    meta = run / "data" / "meta.json"
    meta.write_text(json.dumps({"camera_size": 64, "encoder": random_source}))
    assert run_encoder(run).image_encoder.source == random_source
    meta.write_text(json.dumps({"encoder": "sift(128)"}))
    with pytest.raises(ValueError, match="unknown image encoder 'sift"):
        run_encoder(run)
    # scored with ImageNet weights that this machine lacks: named, not read through a random network
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("ACTAIM2_WEIGHTS_DIR", str(tmp_path / "none"))
    meta.write_text(json.dumps({"encoder": "imagenet:/elsewhere/vgg19-dcbb9e9d.pth"}))
    with pytest.raises(ValueError, match="actaim2 doctor"):
        run_encoder(run)

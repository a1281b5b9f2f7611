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


def test_cli_part_ratio_matches_the_library():
    from actaim2.cli import PART_RATIO, build_parser
    from actaim2.collectors.iterative import CollectionConfig
    from actaim2.collectors.success import PART_RATIO as LIBRARY_PART_RATIO

    parser = build_parser()
    assert PART_RATIO == LIBRARY_PART_RATIO == CollectionConfig().part_ratio
    assert parser.parse_args(["collect", "--objects", "faucet:0", "--out", "x"]).part_ratio == PART_RATIO
    assert parser.parse_args(["success-filter", "evaluate"]).part_ratio == PART_RATIO


def test_cli_reach_matches_the_library_and_zero_turns_it_off():
    from actaim2.cli import REACH, _pipeline_config, build_parser
    from actaim2.collectors.iterative import CollectionConfig
    from actaim2.pipeline import PipelineConfig
    from actaim2.robot import REACH as LIBRARY_REACH

    assert REACH == LIBRARY_REACH == CollectionConfig().reach == PipelineConfig().reach
    parser = build_parser()
    assert parser.parse_args(["collect", "--objects", "faucet:0", "--out", "x"]).reach == REACH
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).reach == REACH
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--set", "reach=0"])).reach is None
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--set", "reach=null"])).reach is None
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--set", "reach=0.7"])).reach == 0.7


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
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--set", "grasp_proposer=contact_graspnet"])
                            ).grasp_proposer == "contact_graspnet"


def test_cli_mode_selector_coverage_and_decoder_reach_the_library():
    import inspect

    from actaim2.cli import DECODERS as CLI_DECODERS
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.modules.mode_selector import DECODERS, ModeSelectorConfig
    from actaim2.objectives import ModeSelectorLoss
    from actaim2.pipeline import PipelineConfig
    from actaim2.trainers import train_mode_selector

    defaults = inspect.signature(train_mode_selector).parameters
    loss_defaults = inspect.signature(ModeSelectorLoss).parameters
    parser = build_parser()
    args = parser.parse_args(["train", "mode-selector", "--dataset", "d", "--out", "o"])
    assert args.coverage_weight == defaults["coverage_weight"].default == loss_defaults["coverage_weight"].default \
        == 1.0
    assert parser.parse_args(["train", "mode-selector", "--dataset", "d", "--out", "o", "--coverage-weight", "0"]
                             ).coverage_weight == 0.0
    # the decoder, named as the library names them
    assert CLI_DECODERS == DECODERS
    assert args.decoder == ModeSelectorConfig().decoder == PipelineConfig().mode_selector_decoder
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--set", "mode_selector_decoder=spatial"])
                            ).mode_selector_decoder == "spatial"
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "mode-selector", "--dataset", "d", "--out", "o", "--decoder", "lstm"])


def test_cli_set_takes_any_pipeline_field_as_json_and_names_what_it_cannot_take(capsys):
    import dataclasses

    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig

    parser = build_parser()

    def config(*argv):
        return _pipeline_config(parser.parse_args(["pipeline", "--out", "x", *argv]))

    cfg = config("--set", "action_predictor_shift=2", "--set", "min_share=0.8", "--set", "objects=[\"door:9\"]",
                 "--set", "action-predictor-view-size=96")
    assert (cfg.action_predictor_shift, cfg.min_share, cfg.objects, cfg.action_predictor_view_size) == \
        (2, 0.8, ["door:9"], 96)
    assert config("--set", "min_share=1").min_share == 1  # an int where a float is wanted
    assert config("--set", "min_share=null").min_share is None
    # the named options win over --set, and --set over the preset
    assert config("--set", "samples=4", "--samples", "2").samples == 2
    assert config("--categories", "--set", "action_predictor_shift=0").action_predictor_shift == 0
    # every field is reachable: --set, or one of the named options
    assert len(dataclasses.fields(PipelineConfig)) <= 25
    for bad, says in (("shift=2", "FIELD a PipelineConfig field"), ("samples", "FIELD=VALUE"),
                      ("samples=two", "'two' is not a <class 'int'>"), ("samples=1.5", "is not a <class 'int'>"),
                      ("samples=true", "is not a <class 'int'>"), ("objects=door:1", "is not a <class 'list'>"),
                      ("samples=0", "samples must be a whole number, 1 or more, got 0"),
                      ("action_predictor_shift=-1", "action_predictor_shift must be a whole number, 0 or more"),
                      ("action_predictor_view_size=100", "must be a positive multiple of 8"),
                      ("encoder=clip", "unknown encoder 'clip'")):
        with pytest.raises(SystemExit, match=says):
            config("--set", bad)
    # the options `actaim2 pipeline --help` lists stay few
    help_text = parser._subparsers._group_actions[0].choices["pipeline"].format_help()
    assert len([line for line in help_text.splitlines() if line.lstrip().startswith("-")]) <= 24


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
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--large", "--set", "min_share=0"])
                            ).min_share == 0
    assert PipelineConfig.large(seed=3).seed == 3
    with pytest.raises(SystemExit):  # one size at a time
        parser.parse_args(["pipeline", "--out", "x", "--large", "--quick"])


def test_cli_categories_preset_trains_on_one_or_two_instances_and_holds_out_another_of_every_category():
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.envs.objects import CATEGORIES, list_procedural
    from actaim2.pipeline import CATEGORY_OBJECTS_SECOND, PipelineConfig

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
    assert cfg.action_predictor_candidates == 3
    assert PipelineConfig().action_predictor_candidates == PipelineConfig.large().action_predictor_candidates == 1
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories",
                                               "--set", "action_predictor_candidates=1"])).action_predictor_candidates == 1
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
    assert (two.per_object, two.samples, two.min_share, two.action_predictor_shift) == (32, 3, 0.8, 2)
    unmoved = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--categories", "2",
                                                  "--set", "action_predictor_shift=0"]))
    assert unmoved.action_predictor_shift == 0
    for bad in (0, 3, 5, True):
        with pytest.raises(ValueError, match="1 or 2 instances of each category"):
            PipelineConfig.categories(bad)
    with pytest.raises(SystemExit):
        parser.parse_args(["pipeline", "--out", "x", "--categories", "4"])


def test_the_presets_set_the_action_predictors_options_and_the_views_match_the_library():
    from actaim2.modules.action_predictor import ActionPredictorConfig
    from actaim2.pipeline import PipelineConfig

    demo, large, six = PipelineConfig(), PipelineConfig.large(), PipelineConfig.categories(2)
    assert demo.action_predictor_shift == large.action_predictor_shift == 0 and six.action_predictor_shift == 2
    assert demo.action_predictor_embedding_pool == large.action_predictor_embedding_pool == 0
    assert six.action_predictor_embedding_pool == 4
    assert demo.action_predictor_candidates == large.action_predictor_candidates == 1
    assert (demo.action_predictor_view_size, demo.action_predictor_view_points) == \
        (ActionPredictorConfig().image_size, ActionPredictorConfig().view_points) == (64, 8192)


def test_pipeline_refuses_bad_options_before_collecting(tmp_path):
    from actaim2.pipeline import PipelineConfig, run_pipeline

    with pytest.raises(ValueError, match="min_share is a share"):
        run_pipeline(tmp_path / "run", PipelineConfig(min_share=1.5))
    with pytest.raises(ValueError, match="action_predictor_view_size must be a positive multiple of 8"):
        run_pipeline(tmp_path / "run", PipelineConfig(action_predictor_view_size=100))
    with pytest.raises(ValueError, match="mode_selector_decoder 'lstm': choose one of"):
        run_pipeline(tmp_path / "run", PipelineConfig(mode_selector_decoder="lstm"))
    cfg = PipelineConfig()
    cfg.action_predictor_view_size = 100  # set after construction: run_pipeline checks it again
    with pytest.raises(ValueError, match="action_predictor_view_size must be a positive multiple of 8"):
        run_pipeline(tmp_path / "run", cfg)
    assert not (tmp_path / "run").exists()


def test_cli_spatial_mode_selector_needs_pixel_features(tmp_path):
    import torch
    from tensordict import TensorDict

    TensorDict({"obs_features": torch.randn(4, 3, 8), "task_embedding": torch.randn(4, 3, 8)}, [4]).memmap(tmp_path / "d")
    with pytest.raises(SystemExit, match=r"--decoder spatial: 8 features are not a PixelEncoder's grid"):
        main(["train", "mode-selector", "--dataset", str(tmp_path / "d"), "--out", str(tmp_path / "ms.pt"),
              "--decoder", "spatial", "--steps", "2"])
    assert not (tmp_path / "ms.pt").exists()


def test_cli_action_predictor_candidates_reach_the_pipeline_and_select_predictor_refuses_bad_runs(tmp_path):
    from actaim2.cli import _pipeline_config, build_parser, main

    parser = build_parser()
    assert _pipeline_config(parser.parse_args(["pipeline", "--out", "x"])).action_predictor_candidates == 1
    cfg = _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--set", "action_predictor_candidates=3"]))
    assert cfg.action_predictor_candidates == 3
    with pytest.raises(SystemExit, match="action_predictor_candidates must be a whole number, 1 or more, got 0"):
        _pipeline_config(parser.parse_args(["pipeline", "--out", "x", "--set", "action_predictor_candidates=0"]))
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


def test_cli_action_predictor_embedding_pool_round_trip_and_refusal_before_collection(tmp_path):
    from actaim2.cli import _pipeline_config, build_parser
    from actaim2.pipeline import PipelineConfig, run_pipeline

    parser = build_parser()
    args = ["pipeline", "--out", "x", "--categories", "2", "--set", "action_predictor_embedding_pool=0"]
    assert _pipeline_config(parser.parse_args(args)).action_predictor_embedding_pool == 0
    args = ["pipeline", "--out", "x", "--set", "action_predictor_embedding_pool=8"]
    assert _pipeline_config(parser.parse_args(args)).action_predictor_embedding_pool == 8
    # the pixel encoder's 16 x 16 grid: 3 cells a side is refused before anything is collected
    with pytest.raises(ValueError, match="action_predictor_embedding_pool: embedding_pool 3 does not divide"):
        run_pipeline(tmp_path / "run", PipelineConfig(action_predictor_embedding_pool=3))
    assert not (tmp_path / "run").exists()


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


def test_dataset_verify_names_the_damage_quarantines_it_and_stats_reads_the_rest_clean(tmp_path, capsys):
    import json

    import torch
    from tensordict import TensorDict

    from actaim2.collectors.dataset import TrajectoryDataset

    root = tmp_path / "ds"
    ds = TrajectoryDataset(root, meta={"camera_size": 8})
    for i in range(4):
        ds.append(TensorDict({"action": torch.full((4, 8), float(i))}, []),
                  {"object": "door:0", "sampler": "random", "round": 0, "cluster": -1, "score": 0.1 * i,
                   "validation": {"delta": [0.4 * (i % 2)]}})
    ds.save_state({"threshold": 0.15})
    (root / "records" / "0000001" / "action.memmap").write_bytes(b"short")
    (root / "records" / "0000002" / "info.json").write_text("garbage{")
    assert main(["dataset", "verify", str(root)]) == 1
    out = capsys.readouterr().out
    assert "0000001: action.memmap" in out and "0000002: info.json: not valid JSON" in out
    assert "2 sound records, 2 damaged" in out
    # stats skips them and says so; --json counts them
    assert main(["dataset", "stats", str(root)]) == 0
    assert "2 damaged records skipped" in capsys.readouterr().out
    assert main(["dataset", "stats", str(root), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["n"] == 2 and sorted(stats["damaged"]) == ["0000001", "0000002"]
    # quarantined, the rest reads clean, and the ids are not reused
    assert main(["dataset", "verify", str(root), "--quarantine", "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert sorted(report["quarantined"]) == ["0000001", "0000002"]
    assert sorted(p.name for p in (root / "quarantine").iterdir() if p.is_dir()) == ["0000001", "0000002"]
    assert main(["dataset", "verify", str(root), "--checksums"]) == 0
    assert "2 sound records, 0 damaged" in capsys.readouterr().out
    assert main(["dataset", "stats", str(root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["damaged"] == {}
    again = TrajectoryDataset(root)
    assert again.append(TensorDict({"action": torch.zeros(4, 8)}, []), {"object": "door:0", "sampler": "random",
                                                                        "round": 0, "cluster": -1, "score": 0.0,
                                                                        "validation": {"delta": [0.0]}}) == "0000004"


def test_a_second_collection_on_the_same_folder_is_refused_at_start_naming_it(tmp_path):
    from actaim2.collectors.dataset import TrajectoryDataset

    root = tmp_path / "ds"
    holder = TrajectoryDataset(root, meta={"camera_size": 64})
    with holder.writer():
        with pytest.raises(SystemExit, match=f"actaim2 collect: .*{root}"):
            main(["collect", "--objects", "faucet:1", "--per-object", "1", "--out", str(root), "--camera-size", "64",
                  "--no-progress"])
    assert len(TrajectoryDataset(root, create=False)) == 0

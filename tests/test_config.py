import dataclasses
import json
from pathlib import Path

import pytest

from edge.config import load_config
from edge.typedconfig import ConfigError, load_yaml
from tests.conftest import ROOT

CELL = ROOT / "configs" / "cell.yaml"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cell.yaml"
    p.write_text(text)
    return p


def test_shipped_default_loads_and_resolves_paths():
    cfg = load_config(CELL)
    keys = cfg.zenoh.cell_keys()
    assert keys["listen"] == ["tcp/127.0.0.1:7447"] and keys["multicast_scouting"] is False
    assert cfg.resolve(cfg.predictor.checkpoint).is_file()
    assert cfg.resolve(cfg.source.replay.path).is_file()
    p = cfg.predictor  # two model processes of one thread each by default; one process holds every thread
    assert (p.model_workers, p.worker_threads) == (2, 1)
    assert (dataclasses.replace(p, workers=1).model_workers, dataclasses.replace(p, workers=1).worker_threads) == (1, 2)
    assert (dataclasses.replace(p, process=False).model_workers, dataclasses.replace(p, process=False).worker_threads) \
        == (1, 2)


def _leaves(mapping: dict, prefix: str = ""):
    for k, v in mapping.items():
        yield from _leaves(v, f"{prefix}{k}.") if isinstance(v, dict) and v else [f"{prefix}{k}"]


def test_the_demo_cell_is_the_packaged_one_and_sets_only_what_the_demo_changes():
    """configs/cell.yaml is what ``edge-predict --demo`` loads from the package, and each value it sets differs
    from the typed default (a default is said once, in edge/config.py)."""
    import functools

    import yaml

    from edge.config import CellConfig
    from edge.files import DEMO_CELL, asset

    assert CELL.read_bytes() == asset(DEMO_CELL).read_bytes()
    cfg, default = load_config(CELL), CellConfig()
    for key in _leaves(yaml.safe_load(CELL.read_text())):
        value, typed = (functools.reduce(getattr, key.split("."), c) for c in (cfg, default))
        assert value != typed, f"{CELL}: {key}: {value!r} is the default in edge/config.py: leave it out"


def test_the_default_hypotheses_are_those_the_default_model_is_calibrated_with():
    from edge.config import PredictorSection
    from edge.files import shipped_path
    from edge.model.checkpoint import load_checkpoint

    default = PredictorSection()
    checkpoint = load_checkpoint(shipped_path(default.checkpoint.removeprefix("shipped:")))
    assert default.hypotheses == checkpoint.info["calibration"]["fitted_on"]["hypotheses"] == 50


def test_every_shipped_name_is_a_file_and_resolves_in_any_configuration(tmp_path):
    from edge.files import SHIPPED, shipped_path

    assert all(shipped_path(name).is_file() for name in SHIPPED)
    cfg = load_config(write(tmp_path, "predictor:\n  checkpoint: shipped:transfusion-cmu-1block\nsource:\n  replay:\n"
                                      "    path: shipped:demo-clips\n"))
    assert cfg.resolve(cfg.predictor.checkpoint) == ROOT / "edge" / "assets" / "transfusion-cmu-1block.safetensors"
    assert cfg.resolve(cfg.source.replay.path) == ROOT / "edge" / "assets" / "demo_clips.npz"


@pytest.mark.parametrize("text, key", [("predictor:\n  checkpoint: shipped:transfusion-h36m\n", "predictor.checkpoint"),
                                       ("source:\n  replay:\n    path: shipped:demo\n", "source.replay.path")])
def test_an_unknown_shipped_name_names_the_key_the_file_and_the_names(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg and f"'{key}'" in msg and "shipped:transfusion-cmu-4block" in msg, msg
    assert "shipped:demo-clips" in msg, msg


def test_trainer_commands_take_a_shipped_model_by_name(capsys):
    from trainer.cli import build_parser

    args = build_parser().parse_args(["eval", "--checkpoint", "shipped:transfusion-cmu-teacher", "--data", "x.npz"])
    assert Path(args.checkpoint) == ROOT / "edge" / "assets" / "transfusion-cmu-teacher.safetensors"
    args = build_parser().parse_args(["compare", "shipped:transfusion-cmu", "shipped:transfusion-cmu-4block",
                                      "--data", "x.npz"])
    assert Path(args.new).name == "transfusion-cmu-4block.safetensors"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["calibrate", "--checkpoint", "shipped:nope", "--data", "x.npz"])
    err = capsys.readouterr().err
    assert "--checkpoint" in err and "shipped:nope" in err and "shipped:transfusion-cmu-1block" in err, err


@pytest.mark.parametrize("text, key, words", [
    ("predictor:\n  hypothesis: 20\n", "predictor.hypothesis", "unknown key"),
    ("predictor:\n  hypotheses: many\n", "predictor.hypotheses", "must be an integer"),
    ("predictor:\n  hypotheses: 0\n", "predictor.hypotheses", "must be in 1..1000"),
    ("filter:\n  motion_model: jerk\n", "filter.motion_model", "one of 'constant_velocity'"),
    ("zenoh:\n  listen: [\"127.0.0.1:7447\"]\n", "zenoh.listen", "must look like tcp/"),
    ("recording:\n  flush_s: 5\n", "recording.flush_s", "(0, 1]"),
    ("log: [1, 2]\n", "log", "must be a mapping"),
    ("source:\n  replay:\n    speed: -1\n", "source.replay.speed", "must be positive"),
    ("predictor:\n  backend: tensorrt\n", "predictor.backend", "one of 'torch', 'onnxruntime'"),
    ("predictor:\n  workers: 3\n", "predictor.workers", "in 1..threads (2)"),
    ("predictor:\n  workers: 2\n  process: false\n", "predictor.workers", "need process: true"),
])
def test_errors_name_the_file_and_the_key(tmp_path, text, key, words):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg and f"'{key}'" in msg and words in msg, msg


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    path = write(tmp_path, "zenoh:\n  mode: peer\n   bad: [\n")
    with pytest.raises(ConfigError, match=r"cell.yaml.*line \d+"):
        load_config(path)


def test_missing_checkpoint_is_named(tmp_path):
    path = write(tmp_path, "predictor:\n  checkpoint: nowhere.safetensors\nsource:\n  kind: zenoh\n")
    with pytest.raises(ConfigError, match="'predictor.checkpoint'.*file not found"):
        load_config(path)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.yaml")


def test_replay_source_cannot_join_a_secured_session(tmp_path):
    (tmp_path / "z.json5").write_text("{}")
    path = write(tmp_path, f"zenoh:\n  config_file: z.json5\npredictor:\n  checkpoint: {ROOT}/edge/assets/"
                           f"transfusion-cmu.safetensors\nsource:\n  kind: replay\n  replay:\n    path: "
                           f"{ROOT}/edge/assets/demo_clips.npz\n")
    with pytest.raises(ConfigError, match="'source.kind'.*edge-replay --zenoh-config"):
        load_config(path)


@pytest.mark.parametrize("name", ["train-cmu.yaml", "train-h36m.yaml", "train-humaneva.yaml", "distill-cmu.yaml",
                                  "distill-cmu-shallow.yaml", "distill-cmu-oneblock.yaml", "distill-cell.yaml",
                                  "finetune-cell.yaml", "final/train-cmu-all.yaml", "final/distill-all.yaml",
                                  "final/distill-all-shallow.yaml", "crossfit/train-cmu-fold1.yaml",
                                  "crossfit/train-cmu-fold2.yaml", "crossfit/distill-fold2.yaml",
                                  "crossfit/distill-fold2-shallow.yaml"])
def test_shipped_trainer_configs_load(name):
    from trainer.config import TrainConfig
    from trainer.distill import DistillConfig

    cfg = load_yaml(ROOT / "configs" / name, DistillConfig if Path(name).name.startswith("distill") else TrainConfig)
    if name == "train-cmu.yaml":  # the shipped model's recipe: the paper's network shape, our parameterisation
        assert cfg.model.prediction == "x0" and cfg.model.heading == "canonical" and cfg.sampling.ddim_steps == 100
    if name == "final/train-cmu-all.yaml":  # the final model: the same recipe, nobody held out
        fold0 = load_yaml(ROOT / "configs" / "train-cmu.yaml", TrainConfig)
        assert cfg.model == fold0.model and cfg.optim == fold0.optim and cfg.sampling == fold0.sampling
        assert cfg.data.validation_fraction == 0 and not cfg.data.validation_subjects


def test_the_calibration_folds_hold_out_every_training_person_once():
    """The cross-fitted calibration (trainer calibrate --cross-fit): fold 0 (configs/train-cmu.yaml) and the
    folds of configs/crossfit/ are the same recipe, each holding out people no other fold holds out, and together
    every person the final teacher trained on, so that each is scored by a model that never saw them."""
    import ast

    from edge.model.checkpoint import load_checkpoint
    from trainer.config import TrainConfig

    fold0 = load_yaml(ROOT / "configs" / "train-cmu.yaml", TrainConfig)
    folds = [fold0] + [load_yaml(p, TrainConfig) for p in sorted((ROOT / "configs" / "crossfit").glob("train-*.yaml"))]
    assert len(folds) == 3
    held = [set(f.data.validation_subjects) for f in folds]
    for f in folds[1:]:
        assert f.model == fold0.model and f.optim == fold0.optim and f.sampling == fold0.sampling
    assert sum(len(h) for h in held) == len(set().union(*held)), held  # nobody in two folds
    final = load_checkpoint(ROOT / "edge" / "assets" / "transfusion-cmu-teacher.safetensors")
    trained = final.info["train_subjects"]
    assert set().union(*held) == set(ast.literal_eval(trained) if isinstance(trained, str) else trained)


@pytest.mark.parametrize("fold", [1, 2])
@pytest.mark.parametrize("depth, shipped", [(2, "transfusion-cmu.safetensors"),
                                            (4, "transfusion-cmu-4block.safetensors")])
def test_the_shipped_recipes_fold_students_are_its_recipe_with_the_folds_people_held_out(fold, depth, shipped):
    """edge/assets/crossfit/residual-fold*-student-*: the students a calibration of the default (two blocks) and
    of the four-block student is cross-fitted with: the same network and distillation, the fold's people held out."""
    import ast

    from edge.model.checkpoint import load_checkpoint
    from trainer.config import TrainConfig

    folds = ROOT / "edge" / "assets" / "crossfit"
    student = load_checkpoint(folds / f"residual-fold{fold}-student-{depth}block.safetensors")
    model = load_checkpoint(ROOT / "edge" / "assets" / shipped)
    assert student.model == model.model and student.rate == model.rate
    assert student.info["distill_iterations"] == model.info["distill_iterations"]
    assert student.info["teacher_sampling"] == model.info["teacher_sampling"]
    clips = student.info["validation_clips"]
    held = {c.split("/")[0] for c in (ast.literal_eval(clips) if isinstance(clips, str) else clips)}
    config = load_yaml(ROOT / "configs" / "crossfit" / f"train-cmu-fold{fold}.yaml", TrainConfig)
    assert held == set(config.data.validation_subjects)


@pytest.mark.parametrize("text, key, words", [
    ("predictor:\n  ddim_steps: 0\n", "predictor.ddim_steps", "at least 1"),
    ("predictor:\n  temperature: 3\n", "predictor.temperature", "(0, 2]"),
    ("predictor:\n  sampler: euler\n", "predictor.sampler", "one of 'ddim', 'dpmsolver'"),
    ("predictor:\n  warm_start_step: -1\n", "predictor.warm_start_step", "at least 0"),
])
def test_sampling_errors_name_the_predictor_key(tmp_path, text, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text))
    assert f"'{key}'" in str(info.value) and words in str(info.value), str(info.value)


@pytest.mark.parametrize("value, backend", [("", "auto"), ("  backend: torch\n", "torch"),
                                            ("  backend: null\n", "torch"), ("  backend: onnxruntime\n", "onnxruntime")])
def test_the_edge_backend_is_auto_unless_the_cell_names_one(tmp_path, value, backend):
    """The edge's default backend is auto; a cell names torch or onnxruntime; null is what the checkpoint
    records, and no checkpoint records a backend: torch."""
    from edge.model.checkpoint import load_checkpoint
    from edge.model.predictor import SamplingConfig

    shipped = ROOT / "edge" / "assets" / "transfusion-cmu.safetensors"
    cfg = load_config(write(tmp_path, f"source:\n  kind: zenoh\npredictor:\n  checkpoint: {shipped}\n" + value))
    ckpt = load_checkpoint(shipped)
    assert SamplingConfig.for_checkpoint(ckpt, cfg.predictor).backend == backend


def test_predictor_sampling_keys_are_overrides_for_the_checkpoint():
    from edge.model.predictor import SamplingConfig

    class Recorded:
        info = {"sampling": {"ddim_steps": 20, "temperature": 0.8}}

    cfg = load_config(CELL)
    # every sampling key left out: the checkpoint's own, and the edge's backend (auto: the faster here)
    assert cfg.predictor.values() == {"backend": "auto"}
    cfg.predictor.ddim_steps = 5
    sampling = SamplingConfig.for_checkpoint(Recorded, cfg.predictor)
    assert (sampling.ddim_steps, sampling.temperature, sampling.backend) == (5, 0.8, "auto")
    same = SamplingConfig.for_checkpoint(Recorded, ddim_steps=5, sampler=None, guidance_scale=None, precision=None,
                                         warm_start_step=None, temperature=None, backend="auto")
    assert same == sampling


@pytest.mark.parametrize("cls, text, key, words", [
    ("train", "model: {width: 30, heads: 4}\n", "model.width", "divisible by heads"),
    ("train", "model: {dct_rows: 200}\n", "model.dct_rows", "cannot exceed"),
    ("train", "model: {prediction: score}\n", "model.prediction", "one of 'eps'"),
    ("train", "sampling: {ddim_steps: 0}\n", "sampling.ddim_steps", "at least 1"),
    ("train", "optim: {weight_decay: -1}\n", "optim.weight_decay", "at least 0"),
    ("train", "run: {device: tpu}\n", "run.device", "one of 'auto'"),
    ("distill", "teacher_sampling: {temperature: 0}\n", "teacher_sampling.temperature", "(0, 2]"),
])
def test_trainer_errors_name_the_file_and_the_key(tmp_path, cls, text, key, words):
    from trainer.config import TrainConfig
    from trainer.distill import DistillConfig

    path = tmp_path / "t.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_yaml(path, TrainConfig if cls == "train" else DistillConfig)
    msg = str(info.value)
    assert str(path) in msg and f"'{key}'" in msg and words in msg, msg


def test_numbers_as_yaml_1_2_writes_them(tmp_path):
    from trainer.config import TrainConfig

    path = tmp_path / "t.yaml"
    path.write_text("optim: {lr: 5e-5, weight_decay: 1E-2}\n")  # PyYAML (YAML 1.1) reads these as strings
    cfg = load_yaml(path, TrainConfig)
    assert cfg.optim.lr == 5e-5 and cfg.optim.weight_decay == 0.01
    path.write_text("optim: {lr: fast}\n")
    with pytest.raises(ConfigError, match="'optim.lr': must be a number, got 'fast'"):
        load_yaml(path, TrainConfig)


def _zenoh_cell(tmp_path, zenoh_yaml: str) -> Path:
    return write(tmp_path, f"zenoh:\n{zenoh_yaml}predictor:\n  checkpoint: {ROOT}/edge/assets/transfusion-cmu.safetensors\n"
                           "source:\n  kind: zenoh\n")


def test_zenoh_file_and_cell_keys_are_layered(tmp_path):
    """The file first, the keys the cell YAML sets over it; a key it leaves out keeps the file's value."""
    from edge.io.zenoh_session import listen_endpoints, zenoh_config

    (tmp_path / "z.json5").write_text('{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:17447"]},'
                                      ' adminspace: {enabled: false}, scouting: {gossip: {enabled: false}}}')
    only_file = load_config(_zenoh_cell(tmp_path, "  config_file: z.json5\n"))
    conf = zenoh_config(only_file)
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:17447"] and json.loads(conf.get_json("mode")) == "router"
    layered = load_config(_zenoh_cell(tmp_path, '  config_file: z.json5\n  listen: ["tcp/127.0.0.1:17448"]\n'
                                                '  connect: ["tcp/127.0.0.1:17449"]\n'))
    conf = zenoh_config(layered)
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:17448"]  # the YAML's key over the file's
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17449"]
    assert json.loads(conf.get_json("mode")) == "router"  # the file's, the YAML does not set it
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    no_file = zenoh_config(load_config(_zenoh_cell(tmp_path, "  cell: a\n")))  # the cell's defaults
    assert listen_endpoints(no_file) == ["tcp/127.0.0.1:7447"] and json.loads(no_file.get_json("mode")) == "peer"
    assert json.loads(no_file.get_json("scouting/multicast/enabled")) is False
    assert json.loads(no_file.get_json("transport/shared_memory/enabled")) is False  # Zenoh's default is on
    opted_in = zenoh_config(load_config(_zenoh_cell(tmp_path, "  shared_memory: true\n")))
    assert json.loads(opted_in.get_json("transport/shared_memory/enabled")) is True


def test_a_broken_zenoh_file_names_the_key_and_the_file(tmp_path):
    from edge.io.zenoh_session import zenoh_config

    (tmp_path / "z.json5").write_text("{mode: ")
    cfg = load_config(_zenoh_cell(tmp_path, "  config_file: z.json5\n"))
    with pytest.raises(ConfigError, match=r"cell.yaml: key 'zenoh.config_file': .*z.json5"):
        zenoh_config(cfg)

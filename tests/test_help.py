"""`tailq <sub> --help` and the constructor signatures the config schemas read from source."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import pytest
from conftest import main_in_fresh_interpreter

from tailq import helpcache, plugins
from tailq.cli import _without_mode_probe, main
from tailq.config import CONF_DIR, NOT_HPARAMS, PRIMARY, hparams_schema, register
from tailq.models import catalog


def _help(capsys, *argv: str) -> str:
    assert main([*argv, "--help"]) == 0
    return capsys.readouterr().out


def _groups(text: str) -> dict[str, str]:
    """group -> its one line, from the help's group section."""
    section = text.split("Config groups", 1)[1].split("Settings", 1)[0].splitlines()[1:]
    rows = [line for line in section if line.strip()]
    return {rows[i].split()[0]: rows[i].split(None, 1)[1] for i in range(0, len(rows), 2)}


def test_train_help_lists_the_user_groups_once_each_without_the_internal_ones(capsys):
    text = _help(capsys, "train")
    groups = _groups(text)
    assert set(groups) == {
        "data",
        "features",
        "split",
        "balance",
        "model",
        "quantiles",
        "trainer",
        "tail",
        "calibrate",
        "method",
        "experiment",
    }
    assert all(line.strip() for line in groups.values())
    assert "schema" not in text and "powered by Hydra" not in text
    assert "anf, aqf, dgp, qr*" in text  # the options, the one in use marked


def test_help_shows_coupling_only_for_a_flow(capsys):
    text = _help(capsys, "train")  # QR reads no transformer
    assert "coupling" not in _groups(text) and "\ncoupling:" not in text
    text = _help(capsys, "train", "model=aqf")
    assert "coupling" in _groups(text) and "\ncoupling:" in text and "n_alpha: 16" in text


def test_help_shows_the_schema_comments_with_their_units(capsys):
    text = _help(capsys, "train")
    assert "duration: 300.0  # s per recording" in text
    assert "stride: 5  # frames" in text
    rollout = _help(capsys, "rollout")
    assert "duration: 10.0  # s per rollout" in rollout and "Config groups" not in rollout


SAMPLES = [-1, 0, 0.5, 1, 2, 1e9, math.inf, "logit", "uniform", "nope", None]


@pytest.mark.parametrize("kind", sorted(catalog.BUILTIN_MODELS))
def test_a_models_schema_read_from_source_is_the_one_read_from_its_class(kind):
    from tailq.models import MODELS

    cls = MODELS[kind]
    static = catalog.model_specs(frozenset(NOT_HPARAMS))[kind]
    imported = catalog.class_spec(cls, "hparam_rules")
    assert static.name == cls.__name__
    assert _fields(static) == _fields(imported)
    assert _behaviour(static.rules) == _behaviour(imported.rules)
    assert [(f.name, f.type, f.default) for f in dataclasses.fields(hparams_schema(cls))] == [
        (n, p.annotation, p.default) for n, p in static.parameters.items() if n not in NOT_HPARAMS
    ]


@pytest.mark.parametrize("name", sorted(catalog.BUILTIN_TRANSFORMERS))
def test_a_transformers_schema_read_from_source_is_the_one_read_from_its_class(name):
    from tailq.models.transforms import TRANSFORMERS

    static = catalog.transformer_specs()[name]
    imported = catalog.class_spec(TRANSFORMERS[name], "param_rules")
    assert _fields(static) == _fields(imported)
    assert _behaviour(static.rules) == _behaviour(imported.rules)


def _fields(spec: catalog.Spec) -> list[tuple]:
    return [
        (n, p.annotation, p.default, p.kind)
        for n, p in spec.parameters.items()
        if n not in NOT_HPARAMS
    ]


def _behaviour(rules: dict) -> dict[str, list]:
    def verdict(check, value):
        try:
            return check(value)
        except TypeError:
            return "TypeError"

    return {k: [verdict(check, v) for v in SAMPLES] for k, check in rules.items()}


def test_a_class_the_reader_cannot_evaluate_is_imported_instead(tmp_path, monkeypatch):
    # a default that is no literal: the reader gives up, and the class itself answers
    (tmp_path / "plugmodel.py").write_text(
        "import math\nclass Odd:\n    rules = {}\n"
        "    def __init__(self, width: int = math.floor(2.5)) -> None:\n        pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = catalog._spec("plugmodel:Odd", "rules", frozenset())
    assert spec.parameters["width"].default == 2


@pytest.mark.parametrize(
    "sub, module",
    [
        ("evaluate", "tailq.evaluation.evaluate"),
        ("report", "tailq.evaluation.report"),
        ("rollout", "tailq.rollout.task"),
    ],
)
def test_threads_is_set_for_the_task(sub, module, monkeypatch, tmp_path):
    import importlib

    import torch

    seen = []
    monkeypatch.setattr(
        importlib.import_module(module), "run", lambda cfg: seen.append(torch.get_num_threads())
    )
    before = torch.get_num_threads()
    wanted = 3 if before != 3 else 2
    key = "runs=[x]" if sub == "report" else "run=x"
    try:
        assert main([sub, key, f"threads={wanted}", f"paths.root={tmp_path}"]) == 0
    finally:
        torch.set_num_threads(before)
    assert seen == [wanted]


def test_threads_below_one_is_a_config_error(capsys, tmp_path):
    assert main(["rollout", "run=x", "threads=0", f"paths.root={tmp_path}"]) == 2
    assert capsys.readouterr().err.strip() == "error: config: threads=0: must be >= 1"


def test_the_idm_parameters_are_the_rollout_idm_schema(capsys, tmp_path):
    from omegaconf import OmegaConf

    from tailq.config import compose
    from tailq.rollout.ego import IDM
    from tailq.rollout.options import IDMParams

    idm = compose("rollout", ["run=x", "rollout.idm.v0=30"]).rollout.idm
    assert OmegaConf.get_type(idm) is IDMParams and issubclass(IDM, IDMParams)
    assert IDM(**vars(OmegaConf.to_object(idm))) == IDM(v0=30.0)
    assert main(["rollout", "run=x", "rollout.idm.s0=0", f"paths.root={tmp_path}"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: config: rollout.idm.s0=0.0: must be a positive number"
    )


def test_sample_filters_read_every_field_of_the_data_config():
    from tailq.config import compose
    from tailq.data.options import SampleFilters

    data = compose(
        "prepare",
        [
            "data.classes=[Car]",
            "data.min_follow_s=3",
            "data.thw_min=0.5",
            "data.thw_max=8",
            "data.lane_change_margin_s=2",
            "data.stride=3",
            "data.action_offset=1",
            "data.drop_overrides=false",
        ],
    ).data
    filters = SampleFilters.from_config(data)
    assert filters == SampleFilters(
        classes=("Car",),
        min_follow_s=3.0,
        thw_min=0.5,
        thw_max=8.0,
        lane_change_margin_s=2.0,
        stride=3,
        action_offset=1,
        drop_overrides=False,
    )
    assert type(filters.stride) is int and type(filters.thw_max) is float


def _fresh(argv: list[str], **env: str) -> tuple[int, bool, str]:
    """``tailq <argv>`` in a fresh interpreter: its exit code, whether it imported Hydra,
    its stdout."""
    code, imported, out, _ = main_in_fresh_interpreter(argv, ("hydra",), **env)
    return code, imported["hydra"], out


def test_a_help_rendered_once_is_read_from_the_cache_without_hydra(tmp_path):
    cache = {helpcache.ENV: str(tmp_path)}
    first = _fresh(["train", "model=aqf", "--help"], **cache)
    again = _fresh(["train", "model=aqf", "--help"], **cache)
    other = _fresh(["train", "--help"], **cache)
    assert first[:2] == (0, True) and again[:2] == (0, False) and again[2] == first[2]
    assert other[1] and other[2] != first[2]  # other arguments: another text, rendered
    assert "aqf*" in first[2] and "qr*" in other[2]
    assert len(list(tmp_path.glob("help-*.txt"))) == 2


def test_help_is_rendered_with_plugins_or_an_unwritable_cache(tmp_path):
    with_plugin = {helpcache.ENV: str(tmp_path), plugins.ENV: "json"}
    assert _fresh(["train", "--help"], **with_plugin)[:2] == (0, True)
    assert _fresh(["train", "--help"], **with_plugin)[:2] == (0, True)
    assert not list(tmp_path.iterdir())
    unwritable = {helpcache.ENV: "/dev/null/tailq-cache"}
    code, hydra, text = _fresh(["train", "--help"], **unwritable)
    assert (code, hydra) == (0, True) and "Config groups" in text


def test_help_after_registrations_in_this_process_is_never_cached():
    # this process imported tailq.config (and so the registries a script may add to)
    assert helpcache.key("train", ["--help"]) is None


def test_the_cache_keeps_the_newest_texts(tmp_path, monkeypatch):
    monkeypatch.setenv(helpcache.ENV, str(tmp_path))
    monkeypatch.setattr(helpcache, "KEEP", 2)
    for k in "abc":
        helpcache.write(k, k * 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["help-b.txt", "help-c.txt"]
    assert helpcache.read("c") == "ccc" and helpcache.read("a") is None


@pytest.mark.parametrize("name", sorted(PRIMARY))
def test_no_primary_config_sets_hydra_mode(name):
    # what makes skipping Hydra's mode probe (cli._without_mode_probe) exact
    from hydra import compose, initialize_config_dir

    register(name)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name=name, return_hydra_config=True)
    assert cfg.hydra.mode is None


def test_the_mode_probe_is_skipped_unless_an_override_sets_the_mode():
    from hydra._internal.hydra import Hydra

    probe = Hydra.get_mode
    with _without_mode_probe(["trainer.epochs=3"]):
        assert Hydra.get_mode is not probe
        assert Hydra.get_mode(None, config_name="train", overrides=[]) is None
    assert Hydra.get_mode is probe
    with _without_mode_probe(["trainer.epochs=3", "hydra.mode=MULTIRUN"]):
        assert Hydra.get_mode is probe


def test_a_start_stores_only_its_own_primary_schema():
    script = (
        "from hydra.core.config_store import ConfigStore\nfrom tailq import config\n"
        "config.register('train')\nprint(sorted(ConfigStore.instance().list('schema')))\n"
        "config.register('synth')\nprint(sorted(ConfigStore.instance().list('schema')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    ).stdout.splitlines()
    first, then = (set(eval(line)) for line in out)  # noqa: S307 (our own printed list)
    assert {"train.yaml", "data", "model"} <= first and "synth.yaml" not in first
    assert then - first == {"synth.yaml"}

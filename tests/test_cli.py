"""The installed tool: version, typed configs, devices, sweeps that survive, completion, logs."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
from dataclasses import fields
from importlib.metadata import version
from pathlib import Path

import pytest
import torch
from conftest import TINY_DATA, compose, last_output, run_cli

from tailq.models import MODELS


def _one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_version_is_the_package_metadata(tmp_path: Path):
    for cmd in (
        [sys.executable, "-m", "tailq", "--version"],
        [sys.executable, "-m", "tailq.cli", "--version"],
    ):
        proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, check=True)
        assert proc.stdout.strip() == f"tailq {version('tailq')}"


def test_python_dash_m_tailq_runs_a_subcommand(tmp_path: Path):
    overrides = [
        f"out={tmp_path / 'syn'}",
        "recordings=1",
        "duration=1",
        f"paths.root={tmp_path / 'runs'}",
    ]
    proc = subprocess.run(
        [sys.executable, "-m", "tailq", "synth", *overrides],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert last_output(proc) == tmp_path / "syn"
    assert (tmp_path / "syn" / "01_tracks.csv").is_file()
    # the log and the command's provenance go under paths.root; the data holds only data
    assert not (tmp_path / "syn" / "log.txt").exists()
    (logged,) = (tmp_path / "runs" / "logs" / "synth").iterdir()
    assert logged.name.endswith("-syn-0")
    assert (logged / "log.txt").read_text().endswith(f"output: {tmp_path / 'syn'}\n")
    stamp = json.loads((logged / "provenance.json").read_text())
    assert stamp["argv"] == ["tailq", "synth", *overrides]
    assert stamp["overrides"] == overrides
    assert stamp["packages"]["python"] == ".".join(map(str, sys.version_info[:3]))


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["synth", "recordings=abc"], ["recordings=abc", "Integer"]),
        (["synth", "out=x", "duration=fast"], ["duration=fast", "Float"]),
        (["train", "trainer.lr=abc"], ["trainer.lr=abc"]),
        (["train", "trainer.seed=abc"], ["trainer.seed=abc"]),
        (["train", "model.hparams.hidden=abc"], ["model.hparams.hidden=abc"]),
        (["train", "model=aqf", "model.hparams.tail_mix=x"], ["model.hparams.tail_mix=x"]),
        (["train", "trainer.epoch=2"], ["trainer.epoch"]),
        (["train", "model=foo"], ["model/foo"]),
        (["prepare", "workers=abc"], ["workers=abc"]),
        (["rollout", "run=x", "rollout.idm.a_max=strong"], ["rollout.idm.a_max=strong"]),
        (["evaluate", "run=x", "bootstrap.n=many"], ["bootstrap.n=many"]),
        (["synth"], ["out"]),
    ],
)
def test_bad_config_values_are_one_line_exit_2(tmp_path: Path, args, needles):
    proc = run_cli(*args, f"paths.root={tmp_path}", cwd=tmp_path, check=False)
    _one_line_error(proc, *needles)
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_every_task_is_a_run_of_cfg_defined_in_the_module_its_subcommand_names():
    import importlib

    from tailq.cli import SUBCOMMANDS

    for name, sub in SUBCOMMANDS.items():
        run = importlib.import_module(sub.module).run
        assert run.__module__ == sub.module, (name, run.__module__)  # not re-exported
        assert list(inspect.signature(run).parameters) == ["cfg"], name


def test_every_model_hyperparameter_is_in_the_config_with_the_constructor_default():
    from tailq.models.registry import init_parameters
    from tailq.models.transforms import TRANSFORMERS

    for kind, cls in MODELS.items():
        hparams = compose("train", [f"model={kind}"]).model.hparams
        expected = {
            n: p.default
            for n, p in init_parameters(cls).items()
            if n not in ("self", "n_features", "n_actions", "norm", "levels", "transformer")
        }  # the quantiles and coupling groups give those
        assert dict(hparams) == expected, kind
    for name, cls in TRANSFORMERS.items():
        coupling = dict(compose("train", [f"coupling={name}"]).coupling)
        expected = {
            n: p.default
            for n, p in inspect.signature(cls.__init__).parameters.items()
            if n != "self"
        }
        assert coupling == {"name": name, "tails": "none", **expected}, name


def test_formerly_hidden_settings_are_overridable_without_plus():
    cfg = compose(
        "train",
        [
            "model=aqf",
            "model.hparams.context=8",
            "model.hparams.tail_mix=0.25",
            "model.hparams.made_hidden=16",
        ],
    )
    assert (
        cfg.model.hparams.context,
        cfg.model.hparams.tail_mix,
        cfg.model.hparams.made_hidden,
    ) == (8, 0.25, 16)
    assert compose("synth", ["out=x", "params.road_length=100"]).params.road_length == 100.0
    assert compose("rollout", ["run=x", "rollout.idm.v0=30"]).rollout.idm.v0 == 30.0


def test_defaults_come_from_the_objects_that_use_them():
    from tailq.data.samples import SampleFilters
    from tailq.data.synthetic.model import DEFAULT_PARAMS, HEAVY_PARAMS
    from tailq.data.synthetic.traffic import SIM_DEFAULTS
    from tailq.evaluation.plan import Settings
    from tailq.models.base import PAPER_LEVELS
    from tailq.models.options import QuantilesConfig
    from tailq.rollout.ego import IDM, IDM_DEFAULTS
    from tailq.rollout.policies import IDMPolicy
    from tailq.runs import PathsConfig

    data = compose("prepare", []).data
    assert SampleFilters.from_config(data) == SampleFilters()
    for option in ("highd", "synthetic"):
        assert SampleFilters.from_config(compose("prepare", [f"data={option}"]).data) == (
            SampleFilters()
        )
    evaluate = compose("evaluate", ["run=x"])
    settings = Settings.from_config(evaluate)  # the typed config itself, a Settings
    assert isinstance(settings, Settings) and (settings.run, settings.tag) == ("x", "eval")
    resolved = PathsConfig(prepared="outputs/prepared", cache="outputs/cache")
    assert Settings(**{f.name: getattr(settings, f.name) for f in fields(Settings)}) == Settings(
        paths=resolved, quantiles=QuantilesConfig(name="paper")
    )
    unsorted = compose("evaluate", ["run=x", "levels=[0.9,0.1]", "device=auto"])
    assert Settings.from_config(unsorted).levels == [0.1, 0.9]
    assert Settings.from_config(unsorted).device == ("cuda" if torch.cuda.is_available() else "cpu")
    assert list(compose("train", []).quantiles.levels) == list(PAPER_LEVELS)
    assert list(evaluate.levels) == list(PAPER_LEVELS)
    idm = compose("rollout", ["run=x"]).rollout.idm
    assert dict(idm) == IDM_DEFAULTS
    assert IDMPolicy(**idm).ego == IDM()
    assert dict(compose("synth", ["out=x"]).params) == {
        **DEFAULT_PARAMS,
        "tail": "light",
        **HEAVY_PARAMS,
        **SIM_DEFAULTS,
    }


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@pytest.mark.parametrize("sub", ["train", "evaluate", "rollout"])
def test_a_missing_device_is_one_line_exit_2(tmp_path: Path, sub):
    extra = [*TINY_DATA] if sub == "train" else ["run=" + str(tmp_path)]
    proc = run_cli(
        sub, *extra, "device=cuda", f"paths.root={tmp_path / 'out'}", cwd=tmp_path, check=False
    )
    _one_line_error(proc, "device=cuda", "CUDA is not available")
    assert not (tmp_path / "out" / "train").exists()


def _train_tiny(tmp_path: Path, *extra: str) -> Path:
    proc = run_cli(
        "train",
        *TINY_DATA,
        "model=qr",
        "trainer.epochs=1",
        "progress=true",
        f"paths.root={tmp_path}",
        *extra,
        cwd=tmp_path,
    )
    return last_output(proc)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_train_evaluate_rollout_on_cuda_and_the_checkpoint_loads_on_cpu(tmp_path: Path):
    from tailq.models import load_model

    run = _train_tiny(tmp_path, "device=cuda")
    model = load_model(run / "model.pt")  # CPU
    assert next(model.parameters()).device.type == "cpu"
    run_cli(
        "evaluate",
        f"run={run}",
        "device=cuda",
        "bootstrap.n=5",
        "figures=false",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
    )
    run_cli(
        "rollout",
        f"run={run}",
        "device=cuda",
        "rollout.scenarios=2",
        "rollout.samples=2",
        "rollout.alphas=[0.5]",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
    )


def test_off_a_terminal_progress_is_plain_lines_and_the_run_keeps_a_log(tmp_path: Path):
    proc = run_cli(
        "train",
        *TINY_DATA,
        "model=dgp",
        "trainer.epochs=2",
        "progress=true",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
    )
    run = last_output(proc)
    epochs = [line for line in proc.stderr.splitlines() if line.startswith("train epoch: ")]
    assert [e.split()[2] for e in epochs] == ["1/2", "2/2"], proc.stderr
    assert "\x1b[" not in proc.stderr  # no live-bar control codes in a pipe
    log = (run / "log.txt").read_text()
    assert "train epoch: 2/2 epochs" in log and f"output: {run}" in log
    assert "DGP on 1d: best epoch" in log
    stamp = json.loads((run / "summary.json").read_text())["provenance"]
    overrides = [
        *TINY_DATA,
        "model=dgp",
        "trainer.epochs=2",
        "progress=true",
        f"paths.root={tmp_path}",
    ]
    assert stamp["argv"] == ["tailq", "train", *overrides]
    assert stamp["overrides"] == overrides
    assert stamp["packages"]["torch"] == torch.__version__
    proc = run_cli(
        "evaluate",
        f"run={run}",
        "bootstrap.n=5",
        "figures=false",
        "progress=true",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
    )
    evaluation = last_output(proc)
    assert any(line.startswith("evaluate ") for line in proc.stderr.splitlines()), proc.stderr
    log = (evaluation / "log.txt").read_text()
    assert log.endswith(f"output: {evaluation}\n") and "evaluate " in log


def _sweep_outcome(proc: subprocess.CompletedProcess) -> dict:
    sweep_dir = last_output(proc)
    assert sweep_dir.parent.name == "sweeps"
    return json.loads((sweep_dir / "sweep.json").read_text())


SYNTH_SWEEP = ["synth", "-m", "out=${paths.root}/syn${hydra:job.num}", "recordings=1"]


def test_a_failing_job_does_not_stop_the_sweep(tmp_path: Path):
    proc = run_cli(
        *SYNTH_SWEEP, "duration=1,-1,2", f"paths.root={tmp_path}", cwd=tmp_path, check=False
    )
    assert proc.returncode == 2, proc.stderr
    outcome = _sweep_outcome(proc)
    assert (outcome["done"], outcome["failed"]) == (2, 1)
    assert [j["status"] for j in outcome["jobs"]] == ["done", "failed", "done"]
    assert "duration=-1" in outcome["jobs"][1]["overrides"]
    assert "duration=-1.0: must be a positive number" in outcome["jobs"][1]["error"]
    assert (tmp_path / "syn2" / "01_tracks.csv").is_file()
    assert "sweep: 2 done, 1 failed" in proc.stdout
    assert "Traceback" not in proc.stderr


def test_a_joblib_sweep_with_a_failing_job(tmp_path: Path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    proc = run_cli(
        *SYNTH_SWEEP,
        "hydra/launcher=local",
        "hydra.launcher.n_jobs=2",
        "duration=1,2,-1",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    outcome = _sweep_outcome(proc)
    assert [j["status"] for j in outcome["jobs"]] == ["done", "done", "failed"]
    assert {j["output"] for j in outcome["jobs"][:2]} == {
        str(tmp_path / "syn0"),
        str(tmp_path / "syn1"),
    }


def test_a_submitit_local_sweep_end_to_end(tmp_path: Path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    proc = run_cli(
        *SYNTH_SWEEP,
        "hydra/launcher=submitit_local",
        "duration=1,2",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
    )
    outcome = _sweep_outcome(proc)
    assert (outcome["done"], outcome["failed"]) == (2, 0)
    for k in (0, 1):
        assert (tmp_path / f"syn{k}" / "01_tracks.csv").is_file()
        assert not (tmp_path / f"syn{k}" / "log.txt").exists()
    logged = {d.name.rpartition("-syn")[2]: d for d in (tmp_path / "logs" / "synth").iterdir()}
    assert sorted(logged) == ["0-0", "1-0"]
    for k in (0, 1):  # each job's own overrides
        job = json.loads((logged[f"{k}-0"] / "provenance.json").read_text())["overrides"]
        assert f"duration={k + 1}" in job, job


def test_the_slurm_preset_composes(tmp_path: Path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    proc = run_cli(
        "train",
        "hydra/launcher=slurm",
        "hydra.launcher.partition=gpu",
        "--cfg",
        "hydra",
        "-p",
        "hydra.launcher",
        cwd=tmp_path,
    )
    for line in (
        "partition: gpu",
        "gpus_per_node: 1",
        "timeout_min: 240",
        "array_parallelism: 32",
        "SlurmLauncher",
    ):
        assert line in proc.stdout, proc.stdout


def _complete(line: str, tmp_path: Path) -> list[str]:
    env = {**os.environ, "COMP_LINE": line, "COMP_POINT": str(len(line))}
    proc = subprocess.run(
        [sys.executable, "-m", "tailq", "-sc", "query=bash"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return proc.stdout.split()


def test_shell_completion(tmp_path: Path):
    env = {**os.environ}
    install = subprocess.run(
        [sys.executable, "-m", "tailq", "--shell-completion", "install=bash"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert install.rstrip().endswith("-F hydra_bash_completion tailq"), install[-200:]
    assert _complete("tailq tr", tmp_path) == ["train"]
    assert set(_complete("tailq ", tmp_path)) == {
        "synth",
        "prepare",
        "train",
        "evaluate",
        "report",
        "rollout",
        "risk",
        "export",
    }
    assert "model=" in _complete("tailq train mod", tmp_path)
    assert {"model=qr", "model=aqf"} <= set(_complete("tailq train model=", tmp_path))
    assert "rollout." in _complete("tailq rollout roll", tmp_path)


def test_schemas_reject_unknown_keys_and_wrong_types_in_process():
    from hydra.errors import ConfigCompositionException

    for override in ("trainer.lrr=0.1", "model.hparams.depth=deep", "split.seed=[1]"):
        with pytest.raises(ConfigCompositionException):
            compose("train", [override])


def test_a_user_config_dir_adds_presets_that_are_typed_too(tmp_path: Path):
    (tmp_path / "mine" / "model").mkdir(parents=True)
    (tmp_path / "mine" / "model" / "small.yaml").write_text(
        "defaults:\n  - qr\n  - _self_\nhparams:\n  hidden: 8\n"
    )
    proc = run_cli(
        "train",
        "--config-dir",
        str(tmp_path / "mine"),
        "model=small",
        "--cfg",
        "job",
        "-p",
        "model.hparams.hidden",
        cwd=tmp_path,
    )
    assert proc.stdout.strip() == "8"
    proc = run_cli(
        "train",
        "--config-dir",
        str(tmp_path / "mine"),
        "model=small",
        "model.hparams.hidden=wide",
        cwd=tmp_path,
        check=False,
    )
    _one_line_error(proc, "model.hparams.hidden=wide")


def test_a_resumed_run_appends_to_its_log(tmp_path: Path):
    run = _train_tiny(tmp_path, "trainer.schedule=plateau")  # a plateau run can be extended
    run_cli("train", f"resume={run}", "trainer.epochs=2", "progress=true", cwd=tmp_path)
    log = (run / "log.txt").read_text()
    assert "train epoch: 1/1 epochs" in log and "train epoch: 2/2 epochs" in log, log
    assert log.count(f"output: {run}") == 2


def test_a_sweep_with_a_config_that_does_not_compose_leaves_no_sweep_dir(tmp_path: Path):
    proc = run_cli(
        "train",
        "-m",
        "model=foo,qr",
        *TINY_DATA,
        f"paths.root={tmp_path / 'out'}",
        cwd=tmp_path,
        check=False,
    )
    _one_line_error(proc, "model/foo")
    assert not (tmp_path / "out").exists() or list((tmp_path / "out").iterdir()) == [], list(
        (tmp_path / "out").rglob("*")
    )


def test_a_closed_stdout_is_not_an_error(tmp_path: Path):
    # `tailq prepare ... | head -1`, with the reader gone before the first line
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tailq",
            "prepare",
            *TINY_DATA,
            "progress=false",
            f"paths.root={tmp_path}",
        ],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=300) == 0 and err == "", err
    (dataset,) = (tmp_path / "prepared").iterdir()
    assert not (dataset / "log.txt").exists()  # the dataset holds its manifest and data only
    (logged,) = (tmp_path / "logs" / "prepare").iterdir()
    assert (logged / "log.txt").read_text().endswith(f"output: {dataset}\n")

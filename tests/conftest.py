"""Shared fixtures: the committed highD-format recordings and a CLI runner."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pytest
import torch

FIXTURES = Path(__file__).parent / "fixtures"
# a plug-in registers its format on import: only the processes that load it as a plug-in may
collect_ignore = ["fixtures/plugins"]
EDGE = FIXTURES / "edge"  # hand-made edge cases, see fixtures/make_edge.py
TINY = FIXTURES / "highd_tiny"  # made by `tailq synth`, see fixtures/README.md


@pytest.fixture(scope="session", autouse=True)
def _help_cache(tmp_path_factory):
    """The tests' ``--help`` texts are cached in a directory of their own, not the user's."""
    from tailq import helpcache

    previous = os.environ.get(helpcache.ENV)
    os.environ[helpcache.ENV] = str(tmp_path_factory.mktemp("help-cache"))
    yield
    if previous is None:
        del os.environ[helpcache.ENV]
    else:
        os.environ[helpcache.ENV] = previous


def run_cli(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``tailq <args>`` in a subprocess, as a user's shell script would."""
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}
    proc = subprocess.run(
        [sys.executable, "-m", "tailq.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"tailq {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
        )
    return proc


def main_in_fresh_interpreter(
    argv: list[str], modules: tuple[str, ...] = (), **env: str
) -> tuple[int, dict[str, bool], str, str]:
    """Run :func:`tailq.cli.main` on ``argv`` in a fresh interpreter (with ``env`` added to
    the environment): its exit code, which of ``modules`` it imported, its stdout and stderr."""
    script = (
        "import json, sys\nfrom tailq.cli import main\ncode = main(sys.argv[1:])\n"
        f"imported = {{m: m in sys.modules for m in {tuple(modules)!r}}}\n"
        "print(json.dumps([code, imported]), file=sys.stderr)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, *argv],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent), **env},
        timeout=300,
    )
    code, imported = json.loads(proc.stderr.strip().splitlines()[-1])
    return code, imported, proc.stdout, proc.stderr


def run_main(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``tailq <args>`` through :func:`tailq.cli.main` in this process: what
    :func:`run_cli` checks (the config, the one-line errors, the exit code, the output line)
    without a new interpreter's imports, for tests whose point is not the process itself."""
    import contextlib
    import io

    from tailq.cli import main

    out, err, argv = io.StringIO(), io.StringIO(), sys.argv
    try:
        with (
            contextlib.chdir(cwd),
            contextlib.redirect_stdout(out),
            contextlib.redirect_stderr(err),
        ):
            code = main(list(args))
    finally:
        sys.argv = argv  # Hydra reads its arguments from there
    proc = subprocess.CompletedProcess(["tailq", *args], code, out.getvalue(), err.getvalue())
    if check and code != 0:
        raise AssertionError(
            f"tailq {' '.join(args)} failed ({code}):\n{proc.stdout}\n{proc.stderr}"
        )
    return proc


def last_output(proc: subprocess.CompletedProcess) -> Path:
    """The path of the ``output: <path>`` line every subcommand prints last."""
    line = proc.stdout.strip().splitlines()[-1]
    assert line.startswith("output: "), proc.stdout
    return Path(line.removeprefix("output: "))


@pytest.fixture
def edge_copy(tmp_path: Path) -> Path:
    """A writable copy of the hand-made edge recording."""
    dst = tmp_path / "edge"
    shutil.copytree(EDGE, dst)
    return dst


TINY_DATA = [f"data.root={TINY}", "data=highd", "data.stride=1", "data.min_follow_s=1"]


def compose(config: str, overrides: list[str]):
    """Compose a primary config the way the CLI does, for in-process tasks."""
    from tailq.config import compose as tailq_compose

    return tailq_compose(config, overrides)


@pytest.fixture
def tiny_prepared(tmp_path: Path):
    """The tiny fixture prepared (1d) into a temporary root."""
    from tailq.prepare import prepare_dataset

    cfg = compose("prepare", [*TINY_DATA, f"paths.root={tmp_path}", "progress=false"])
    return prepare_dataset(cfg, progress=False)


_STANDARD_NORMAL = NormalDist()
norm_ppf = np.vectorize(_STANDARD_NORMAL.inv_cdf, otypes=[float])  # Φ⁻¹, without scipy
norm_cdf = np.vectorize(_STANDARD_NORMAL.cdf, otypes=[float])
norm_pdf = np.vectorize(_STANDARD_NORMAL.pdf, otypes=[float])


# Rollouts ------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def trained(tmp_path_factory) -> Path:
    """A quickly trained QR run on one generated known-truth recording (CLI train)."""
    root = tmp_path_factory.mktemp("rollout")
    done = run_main(
        "train",
        f"paths.root={root}",
        "data.recordings=1",
        "data.duration=60",
        "trainer.epochs=1",
        "model.hparams.hidden=8",
        "model.hparams.depth=1",
        "progress=false",
        cwd=FIXTURES.parent.parent,
    )
    return last_output(done)


def run_with_variants(trained: Path, tmp_path: Path, fit) -> Path:
    """A copy of the session's trained run whose ``summary.json`` also holds what
    ``fit(model, s, a, feature_names)`` returns (e.g. ``{"tail": ...}``), fitted on the
    validation split of its dataset."""
    import tailq
    from tailq.data.dataset import load_prepared

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    summary = json.loads((run / "summary.json").read_text())
    prepared = load_prepared(summary["dataset"])
    s, a = (torch.tensor(x, dtype=torch.float32) for x in prepared.arrays("val"))
    summary.update(fit(tailq.load(run).base, s, a, prepared.feature_names))
    (run / "summary.json").write_text(json.dumps(summary))
    return run


def fixed_level_rollout(run: Path, root: Path, alpha: float) -> list[str]:
    """The overrides of a small ``tailq rollout`` of ``run`` at one fixed level, no IDM."""
    return [
        f"run={run}",
        f"paths.root={root}",
        "rollout.scenarios=2",
        "rollout.duration=2",
        "rollout.plot_scenarios=0",
        "rollout.mode=fixed",
        f"rollout.alphas=[{alpha}]",
        "rollout.baseline_idm=false",
        "progress=false",
    ]


@pytest.fixture(scope="session")
def scenarios(trained):
    """Twelve 4 s test-split scenarios of :func:`trained`'s dataset."""
    import json

    from tailq.data.dataset import load_prepared
    from tailq.rollout import held_out_scenarios

    summary = json.loads((trained / "summary.json").read_text())
    return held_out_scenarios(load_prepared(summary["dataset"]), duration_s=4.0, count=12, seed=0)


@pytest.fixture(scope="session")
def edge_pair():
    """Scenarios of the hand-made edge recording's one leader-follower pair."""
    from tailq.data.formats.highd import read_recording, to_tracks
    from tailq.data.scenario_tracks import scenario_frame
    from tailq.rollout.scenarios import recording_scenarios, select_scenarios

    tracks = scenario_frame(to_tracks(read_recording(EDGE, 1)))
    table, arrays = recording_scenarios(tracks, steps=98)
    return select_scenarios([table], [arrays], 5, 0, 25.0, "front_to_rear")


class StandIn(torch.nn.Module):
    """A monotone quantile stand-in: IDM on the features plus an increasing offset in alpha."""

    n_actions = 1
    fixed_levels = None

    def __init__(self) -> None:
        super().__init__()
        self.unused = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))

    def _idm(self, s):
        dhw, v, v_lead = s[:, 0], s[:, 3], s[:, 4]
        s_star = 2.0 + v * 1.5 + v * (v - v_lead) / (2 * 1.5**0.5)
        return 1.0 - (v / 33.3) ** 4 - (s_star / dhw.clamp(min=0.1)) ** 2  # (N,)

    def quantiles(self, s, alphas, a_cond=None):
        return (self._idm(s)[:, None] + 0.6 * torch.logit(alphas)[None])[..., None]  # (N, L, 1)

    def quantiles_at(self, s, u, a_cond=None):
        return self._idm(s)[:, None] + 0.6 * torch.logit(u)  # (N, 1)

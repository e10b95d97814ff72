"""Shared fixtures: the committed highD-format recordings and a CLI runner."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
EDGE = FIXTURES / "edge"  # hand-made edge cases, see fixtures/make_edge.py
TINY = FIXTURES / "highd_tiny"  # made by `tailq synth`, see fixtures/README.md


def run_cli(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``tailq <args>`` in a subprocess, as a user's shell script would."""
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}
    proc = subprocess.run([sys.executable, "-m", "tailq.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"tailq {' '.join(args)} failed ({proc.returncode}):\n"
                             f"{proc.stdout}\n{proc.stderr}")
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

"""Sweeps that survive: each job's outcome on disk, the sweep's summary and its exit code."""

from __future__ import annotations

import contextlib
import json
import sys
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from tailq.errors import user_message
from tailq.runs import atomic_write_json

__all__ = ["Job", "job", "SweepSummary", "summarise", "raise_pending", "exit_code"]

JOBS_DIR = "jobs"  # <sweep dir>/jobs/<num>.json: one outcome per job
_outcome: dict[str, Any] = {}  # the finished sweep of this process, for main()'s exit code
# A single run's error, held until Hydra has returned: raised inside the task, Hydra would
# first print its own "Error executing job" line.
_pending: list[BaseException] = []


@dataclass
class Job:
    """What a task reports: its output path (None until it has one)."""

    output: Any = None


def _multirun() -> tuple[Path, int, list[str]] | None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
        return None
    hc = HydraConfig.get()
    return Path(hc.sweep.dir), int(hc.job.num), list(hc.overrides.task)


@contextlib.contextmanager
def job(cfg: DictConfig) -> Iterator[Job]:
    """Run one task. Outside a sweep, an error is re-raised by :func:`raise_pending` at the
    CLI's boundary. In a sweep, it is printed (one line for a user error, a traceback for a
    bug) and recorded in ``<sweep>/jobs/<num>.json``, so that the other jobs still run.
    """
    where = _multirun()
    current = Job()
    if where is None:
        try:
            yield current
        except Exception as err:
            _pending.append(err)
        return
    sweep_dir, num, overrides = where
    record = {"num": num, "overrides": overrides, "status": "running", "output": None,
              "error": None}
    path = sweep_dir / JOBS_DIR / f"{num}.json"
    atomic_write_json(path, record)
    try:
        yield current
        record |= {"status": "done", "output": None if current.output is None
                   else str(current.output)}
    except Exception as err:
        message = user_message(err)
        if message is None:
            traceback.print_exc()
            message = f"internal error {type(err).__name__}: {err}"
        print(f"error: job {num} ({' '.join(overrides)}): {message}", file=sys.stderr,
              flush=True)
        record |= {"status": "failed", "error": message}
    atomic_write_json(path, record)


def summarise(sweep_dir: str | Path) -> dict[str, Any]:
    """The outcomes of every job of a sweep; a job that left no final outcome (killed) counts
    as failed.

    Example:
        >>> import tempfile
        >>> summarise(tempfile.mkdtemp())["failed"]
        0
    """
    sweep_dir = Path(sweep_dir)
    jobs = []
    for path in sorted((sweep_dir / JOBS_DIR).glob("*.json"), key=lambda p: int(p.stem)):
        record = json.loads(path.read_text(encoding="utf-8"))
        if record["status"] == "running":
            record |= {"status": "failed", "error": "the job ended without an outcome (killed?)"}
        jobs.append(record)
    failed = sum(j["status"] != "done" for j in jobs)
    return {"sweep_dir": str(sweep_dir), "jobs": jobs, "done": len(jobs) - failed,
            "failed": failed}


class SweepSummary(Callback):
    """Hydra callback: at the end of a multirun, summarise its jobs into ``sweep.json`` and
    print one line per job, then ``output: <sweep dir>`` last."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        summary = summarise(config.hydra.sweep.dir)
        atomic_write_json(Path(summary["sweep_dir"]) / "sweep.json", summary)
        print(f"sweep: {summary['done']} done, {summary['failed']} failed")
        for j in summary["jobs"]:
            detail = j["output"] if j["status"] == "done" else j["error"]
            print(f"  {j['status']:6s} #{j['num']} {' '.join(j['overrides'])}: {detail}")
        print(f"output: {summary['sweep_dir']}", flush=True)
        _outcome.update(summary)


def raise_pending() -> None:
    """Re-raise the error of the single run that just ended in this process, if any."""
    if _pending:
        raise _pending.pop()


def exit_code() -> int:
    """2 when the sweep that just ran in this process had a failed job, else 0."""
    return 2 if _outcome.get("failed") else 0

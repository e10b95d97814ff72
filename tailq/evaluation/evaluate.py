"""``tailq evaluate``: score trained runs on a test split: pinball, coverage, oracle ratio, CIs."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from rich.console import Console

from tailq.console import console as tailq_console
from tailq.data.dataset import Prepared, load_prepared
from tailq.errors import TailqError
from tailq.evaluation.figure_formats import figure_formats
from tailq.evaluation.oracle import dataset_oracle
from tailq.evaluation.plan import Method, Settings, baseline_index
from tailq.evaluation.scoring import score_dataset
from tailq.evaluation.sources import SCHEMA_VERSION, find_runs, load_methods, run_entries
from tailq.runs import atomic_write_json, discard_on_failure, new_run_dir, provenance

__all__ = ["evaluate_methods", "write_outputs", "run"]


def _trained_names(method: Method) -> tuple[list[str], list[str]] | None:
    """The feature and action names a run was trained on, from its dataset or feature set."""
    dataset = method.summary.get("dataset")
    if dataset and (Path(dataset) / "manifest.json").is_file():
        trained = load_prepared(dataset)
        return trained.feature_names, trained.action_names
    from tailq.data.features import ACTION_SETS, FEATURE_SETS

    fs = method.summary.get("feature_set")
    if fs in FEATURE_SETS:
        return list(FEATURE_SETS[fs]), list(ACTION_SETS[fs])
    return None


def _check_compatible(method: Method, prepared: Prepared) -> None:
    trained = _trained_names(method)
    if trained is not None and (
        trained[0] != prepared.feature_names or trained[1] != prepared.action_names
    ):
        raise TailqError(
            f"{method.run or method.name}: trained on features {trained[0]} -> {trained[1]},"
            f" but {prepared.path} has {prepared.feature_names} -> {prepared.action_names}"
        )
    model = method.model
    for attr, want in (
        ("n_features", prepared.feature_names),
        ("n_actions", prepared.action_names),
    ):
        got = getattr(model, attr, len(want))
        if got != len(want):
            raise TailqError(
                f"{method.run or method.name}: model has {attr}={got}, but"
                f" {prepared.path} has {len(want)} ({want})"
            )


def evaluate_methods(
    methods: Sequence[Method],
    settings: Settings,
    dataset: str | Path | None = None,
) -> dict:
    """Score every method on its own run's dataset (or all on ``dataset``): the metrics.json dict.

    Methods sharing a dataset are scored in one pass, so their paired differences and CIs use
    the same rows and the same vehicle resamples.
    """
    groups: dict[Path, list[Method]] = {}
    for m in methods:
        path = dataset if dataset is not None else m.summary.get("dataset")
        if path is None:
            raise TailqError(f"{m.run}: summary.json names no dataset; pass dataset=DIR")
        groups.setdefault(Path(path).resolve(), []).append(m)
    if settings.baseline is not None and baseline_index(methods, settings.baseline) is None:
        raise TailqError(
            f"baseline={settings.baseline!r} is none of the evaluated runs"
            f" {[m.name for m in methods]}"
        )
    out: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "kind": "tailq.evaluate",
        **provenance(),
        "subset": settings.subset,
        "levels": settings.levels,
        "intervals": {k: list(v) for k, v in settings.intervals.items()},
        "crps_grid": settings.crps_grid,
        "bootstrap": {
            **dataclasses.asdict(settings.bootstrap),
            "unit": "vehicle (recording_id, vehicle_id)",
        },
        "units": "m/s^2",
        "methods": [],
        "oracle": [],
        "differences": [],
    }
    for path, group in groups.items():
        prepared = load_prepared(path)
        for m in group:
            _check_compatible(m, prepared)
        entries, oracle, diffs = score_dataset(prepared, group, settings, dataset_oracle(prepared))
        out["methods"] += entries
        out["oracle"] += [oracle] if oracle is not None else []
        out["differences"] += [d | {"dataset": str(path)} for d in diffs]
    return out


def write_outputs(
    metrics: dict, out: Path, figures: Sequence[str] = ("png",), console: Console | None = None
) -> Path:
    """Write metrics.json, the tables and the figures (in each of the formats ``figures``,
    none if empty) into ``out``; print the terminal table."""
    from tailq.evaluation import tables

    atomic_write_json(out / "metrics.json", metrics)
    tables.write_tables(metrics, out)
    if figures:
        from tailq.evaluation import figures as F

        F.write_figures(metrics, out, figures)
    # a pipe gets 80 columns by default, too narrow for nine levels
    tables.print_tables(metrics, console or tailq_console())
    return out


def run(cfg: DictConfig) -> Path:
    settings = Settings.from_config(cfg)
    entries = run_entries(
        OmegaConf.select(cfg, "run"), "evaluate needs run=<run dir>, run=[a,b] or run=<sweep dir>"
    )
    methods = load_methods(find_runs(entries), settings.device)
    metrics = evaluate_methods(methods, settings, cfg.get("dataset"))
    metrics["config"] = OmegaConf.to_container(cfg, resolve=True)
    out = new_run_dir(cfg.paths.root, "evaluate", str(cfg.tag))
    with discard_on_failure(out):  # a full disk or Ctrl-C leaves no half-written evaluation
        write_outputs(metrics, out, figure_formats(cfg.figures))
    for entry in metrics["methods"]:  # why a method lacks some levels (also in metrics.json)
        if entry.get("note"):
            print(f"note: {entry['name']}: {entry['note']}", flush=True)
    return out

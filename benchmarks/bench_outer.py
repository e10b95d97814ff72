"""Outer levels over seeds: oracle ratios at 0.001 and 0.999 of trainer recipes, with fit times."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.bench_models import LEVELS, Scorer
from benchmarks.bench_training import METHODS
from benchmarks.common import markdown_row, train_run
from tailq.models import load_model

SHOWN = (0.001, 0.01, 0.5, 0.99, 0.999)  # the columns of the table; all levels are scored
CENTRAL = [a for a in LEVELS if 0.05 <= a <= 0.95]


def demo_dataset(tmp: Path, dataset: str | None):
    """``dataset`` loaded, or the data ``make demo`` trains on (``data=synthetic`` with its
    defaults: 4 recordings × 300 s, seed 0) prepared in ``tmp``."""
    from tailq.config import compose
    from tailq.data.dataset import load_prepared
    from tailq.prepare import prepare_dataset

    if dataset:
        return load_prepared(dataset)
    return prepare_dataset(
        compose("prepare", [f"paths.root={tmp}", "progress=false"]), progress=False
    )


def study(
    methods: list[str],
    recipes: dict[str, list[str]],
    seeds: list[int],
    dataset: str | None,
) -> list[dict]:
    """One run per method, recipe and trainer seed, recipes side by side within a seed (so that
    the shared machine's load hits them alike); each run's ratios to the oracle per level."""
    runs = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        prepared = demo_dataset(tmp, dataset)
        scorer = Scorer(prepared)
        for seed in seeds:
            for method in methods:
                for recipe, overrides in recipes.items():
                    summary = train_run(
                        tmp,
                        prepared.path,
                        [*METHODS[method], *overrides, f"trainer.seed={seed}"],
                        epochs=None,
                        patience=None,
                    )
                    loss = scorer.model(load_model(summary["run_dir"] / "model.pt"))
                    runs.append(
                        {
                            "method": method,
                            "recipe": recipe,
                            "seed": seed,
                            "ratio": (loss / scorer.oracle).tolist(),
                            "fit_s": summary["train_seconds"],
                            "epochs": summary["epochs_run"],
                            "n_train": prepared.manifest["rows"]["train"],
                            "n_test": len(scorer.actions),
                        }
                    )
                    print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
    return runs


def table(runs: list[dict]) -> str:
    """Median over seeds per method and recipe (with the min–max at the outer levels), the
    worst central level's median, and the median fit time."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["method"], r["recipe"]), []).append(r)
    cols = [LEVELS.index(a) for a in SHOWN]
    central = [LEVELS.index(a) for a in CENTRAL]
    lines = [
        "| method | recipe | seeds | "
        + " | ".join(f"{a:g}" for a in SHOWN)
        + " | 0.001 min–max | 0.999 min–max | worst 0.05–0.95 | fit s |",
        "|" + " --- |" * (len(SHOWN) + 7),
    ]
    for (method, recipe), group in groups.items():
        ratio = np.array([r["ratio"] for r in group])  # (seeds, L)
        med = np.median(ratio, axis=0)
        spread = [f"{ratio[:, k].min():.4f}–{ratio[:, k].max():.4f}" for k in (0, -1)]
        fit = float(np.median([r["fit_s"] for r in group]))
        lines.append(
            markdown_row(f"{method} | {recipe} | {len(group)}", med[cols])
            + f" {spread[0]} | {spread[1]} | {med[central].max():.4f} | {fit:.1f} |"
        )
    first = runs[0]
    return "\n".join(
        [
            f"{first['n_train']:,} training rows, {first['n_test']:,} test rows (override rows"
            " excluded). Test pinball loss / the oracle's, median over the trainer seeds; fit"
            " time: median seconds of `train_seconds`, 1 torch thread.",
            "",
            *lines,
        ]
    )


def _recipe(text: str) -> tuple[str, list[str]]:
    name, _, overrides = text.partition("=")
    return name, [o for o in overrides.split(",") if o]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--methods", nargs="*", default=["QR", "QR-noncrossing", "AQF-nlsq"])
    parser.add_argument(
        "--recipe",
        action="append",
        type=_recipe,
        help="NAME=override,override (repeatable); default: the trainer defaults only",
    )
    parser.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    parser.add_argument("--dataset", help="a prepared dataset instead of the demo's data")
    parser.add_argument("--raw", help="also write every run's ratios to this JSON file")
    parser.add_argument("--from-raw", nargs="*", help="tabulate these raw files, train nothing")
    args = parser.parse_args()
    if args.from_raw:
        result = [r for p in args.from_raw for r in json.loads(Path(p).read_text())]
    else:
        with contextlib.redirect_stdout(sys.stderr):  # training logs are not the result
            result = study(
                args.methods,
                dict(args.recipe) if args.recipe else {"defaults": []},
                args.seeds,
                args.dataset,
            )
        if args.raw:
            Path(args.raw).write_text(json.dumps(result, indent=1))
    print(table(result))

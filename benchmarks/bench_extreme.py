"""Extreme levels on two known truths, a light and a heavy braking tail: each method's quantile
error to the oracle, read off directly and with every tail it fitted; conformal coverage."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import known_truth_dataset, markdown_row, train_run
from tailq.config import compose
from tailq.data.synthetic.model import HEAVY_PARAMS, Oracle, resolve_params, tail_of
from tailq.evaluation.plan import level_key
from tailq.models.base import PAPER_LEVELS

LEVELS = [1e-6, 1e-5, 1e-4, 0.001, 0.999, 0.9999, 0.99999, 1 - 1e-6]  # issue 21's
TRUTHS = ("light", "heavy")  # the generator's braking tails (docs/synthetic.md)
# name -> train overrides. Every run is scored as trained (read off directly) and with each
# variant it fitted (+GPD: evaluate loads them as tailq.load(run, variant=...) does), so a new
# tail option adds its rows by config alone. DGP read off is the light-tailed (Gaussian)
# extrapolation, which the heavy truth must show failing.
METHODS = {
    "qr": ["method=qr", "tail=gpd"],
    "qr-noncrossing": ["method=qr-noncrossing", "tail=gpd"],
    "dgp": ["method=dgp", "tail=gpd"],
    "anf-affine": ["method=anf-affine", "tail=gpd"],
    "anf-nlsq": ["method=anf-nlsq", "tail=gpd"],
    "aqf-affine": ["method=aqf-affine", "tail=gpd"],
    "aqf-nlsq": ["method=aqf-nlsq", "tail=gpd"],
    "qr-extreme": ["method=qr", "quantiles=extreme"],  # QR trained directly at 1e-5 ... 0.99999
}
# further tails, chosen with --methods: today's tail=gpd before it became state-dependent
# (one shape and scale factor per tail), and the tail-adaptive flows read off directly
OPTIONAL = {
    "qr-gpd-constant": ["method=qr", "tail=gpd", "tail.shape=constant", "tail.scale=spread"],
    "aqf-nlsq-gpd-constant": [
        "method=aqf-nlsq",
        "tail=gpd",
        "tail.shape=constant",
        "tail.scale=spread",
    ],
    "anf-nlsq-ttf": ["method=anf-nlsq", "coupling.tails=ttf"],
    "aqf-nlsq-ttf": ["method=aqf-nlsq", "coupling.tails=ttf"],
}
# the methods (method=<name>) also trained with calibrate=conformal (80 % of the vehicles
# train, 20 % calibrate), for coverage at the paper's levels
CONFORMAL = ["qr", "qr-noncrossing", "dgp", "anf-affine", "anf-nlsq", "aqf-affine", "aqf-nlsq"]


def _keys(levels: list[float]) -> list[str]:
    return [f"{a:g}" for a in levels]


def _oracle_rows(prepared, levels: list[float]) -> tuple[np.ndarray, list[str], int]:
    """Over the test rows the oracle governs (override rows out): its own spread mean
    |q_α − q_0.5| (L,), averaged over dims as the quantile error is; table rows on a heavy
    truth (the share of states whose a_lon quantile is the friction limit, and the error of the
    light law's exact quantiles: a perfect light-tailed extrapolation); and the rows."""
    from tailq.evaluation.oracle import dataset_oracle

    test = prepared.frame("test")
    clean = ~test["override"].to_numpy(bool)
    s = test[prepared.feature_names].to_numpy(np.float64)[clean]
    a = test[prepared.action_names].to_numpy(np.float64)[clean]
    oracle = dataset_oracle(prepared)
    alphas = np.array([*levels, 0.5])
    q = oracle.quantiles(s, alphas, a, prepared.feature_set)  # (N, L + 1, D)
    spread = np.abs(q[:, :-1] - q[:, -1:]).mean(axis=(0, 2))
    extra = []
    if tail_of(oracle.params) == "heavy":
        light = Oracle(
            resolve_params(
                {k: v for k, v in oracle.params.items() if k not in HEAVY_PARAMS}, tail="light"
            )
        )
        err = np.abs(light.quantiles(s, alphas, a, prepared.feature_set) - q)[:, :-1]
        extra = [
            markdown_row(
                "oracle: states on the friction limit",
                (q[:, :-1, 0] == oracle.params["accel_min"]).mean(axis=0),
                "{:.1%}",
            ),
            _error_row("light law's exact quantiles", err.mean(axis=(0, 2)), spread),
        ]
    return spread, extra, int(clean.sum())


def _error_row(label: str, errors, spread: np.ndarray) -> str:
    """A table row of quantile errors (m/s², None: no such level), each also relative to the
    oracle's spread at its level."""
    return (
        f"| {label} | "
        + " | ".join(
            "–" if e is None else f"{e:.3f} ({100 * e / d:.1f} %)"
            for e, d in zip(errors, spread, strict=True)
        )
        + " |"
    )


EVIDENCE = (1e-5, 1e-4, 1 - 1e-4, 1 - 1e-5)  # evaluate's oracle-free exceedance levels


def _times_alpha(rate: float, alpha: float) -> float:
    """A rate of a < q̂_α as a multiple of the tail probability it should have (1: exact)."""
    return (1 - rate if alpha > 0.5 else rate) / min(alpha, 1 - alpha)


def _evidence(runs: dict[str, Path], entries, truth: str) -> list[str]:
    """The oracle-free tables: each method's test exceedance rate of its first action dim with
    the Clopper–Pearson 95 % CI (✗: α outside it) and the rows beyond q̂; the fit times."""
    lines = [
        "",
        f"Oracle-free evidence, {truth} tail (`tailq evaluate`'s exceedance check, first"
        " action dim): test rate of a < q̂ (×α), its exact 95 % CI (×α), rows beyond q̂;"
        " ✗: α outside the CI:",
        "",
        "| method | " + " | ".join(_keys(list(EVIDENCE))) + " |",
        "|" + " --- |" * (len(EVIDENCE) + 1),
    ]
    for name, run_dir in runs.items():
        for e in entries(run_dir):
            label = name if e["variant"] is None else f"{name}+{e['variant']}"
            per = next(iter(((e.get("exceedance") or {}).get("per_dim") or {None: {}}).values()))
            cells = []
            for alpha in EVIDENCE:
                c = per.get(level_key(alpha))
                if c is None:
                    cells.append("–")
                    continue
                lo, hi = sorted(_times_alpha(x, alpha) for x in c["ci"])
                cells.append(
                    f"{_times_alpha(c['rate'], alpha):.2f} [{lo:.2f}, {hi:.2f}] {c['beyond']}"
                    + (" ✗" if c["outside"] else "")
                )
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Fit times, {truth} tail (s, wall, on the shared machine): training, the tail fit,"
        " and the tail's share of the training time:",
        "",
        "| method | train | tail fit | tail / train |",
        "| --- | --- | --- | --- |",
    ]
    for name, run_dir in runs.items():
        summary = json.loads((run_dir / "summary.json").read_text())
        seconds = (summary.get("tail") or {}).get("seconds")
        train = summary["train_seconds"]
        lines.append(
            markdown_row(
                name,
                [train, seconds, None if seconds is None else 100 * seconds / train],
                "{:.1f}",
            )
        )
    return lines


def _truth(
    tmp: Path,
    truth: str,
    recordings: int,
    minutes: float,
    dataset: str | None,
    methods: dict[str, list[str]],
    tail: list[str],
    conformal: list[str],
    calibrate: list[str],
) -> tuple[int, list[str]]:
    """Train, evaluate and tabulate every method on one truth: (train rows, markdown lines)."""
    from tailq.evaluation.evaluate import run as evaluate

    prepared = known_truth_dataset(tmp, recordings, minutes, dataset, tail=truth)
    known = prepared.manifest["oracle"]
    if known is None or tail_of(known["params"]) != truth:
        raise SystemExit(f"{prepared.path}: not known-truth data with a {truth} braking tail")
    runs = {
        name: train_run(
            tmp,
            prepared.path,
            [*overrides, *(tail if any(o.startswith("tail=") for o in overrides) else [])],
            None,
            None,
        )["run_dir"]
        for name, overrides in methods.items()
    }
    calibrated = {
        name: train_run(
            tmp, prepared.path, [f"method={name}", "calibrate=conformal", *calibrate], None, None
        )["run_dir"]
        for name in conformal
    }
    levels = sorted({*LEVELS, 0.5, *PAPER_LEVELS})
    out = evaluate(
        compose(
            "evaluate",
            [
                f"run=[{','.join(str(r) for r in [*runs.values(), *calibrated.values()])}]",
                f"levels=[{','.join(_keys(levels))}]",
                f"paths.root={tmp}",
                "progress=false",
                "figures=false",
                "crps_grid=0",
            ],
        )
    )
    metrics = json.loads((out / "metrics.json").read_text())
    spread, extra, rows = _oracle_rows(prepared, LEVELS)
    (oracle,) = metrics["oracle"]
    assert oracle["rows"] == rows, (oracle["rows"], rows)  # the rows every method is scored on

    def entries(run_dir: Path) -> list[dict]:  # as trained first, then its variants
        return sorted(
            (e for e in metrics["methods"] if e["run"] == str(run_dir)),
            key=lambda e: e["variant"] is not None,
        )

    head = "| method | " + " | ".join(_keys(LEVELS)) + " |"
    rule = "|" + " --- |" * (len(LEVELS) + 1)
    lines = [
        head,
        rule,
        markdown_row("oracle spread mean \\|q_α − q_0.5\\|", spread, "{:.3f}"),
        *extra,
    ]
    for name, run_dir in runs.items():
        for e in entries(run_dir):
            label = name if e["variant"] is None else f"{name}+{e['variant']}"
            errors = [
                (e.get("quantile_error") or {}).get(k, {}).get("value") for k in _keys(LEVELS)
            ]
            lines.append(_error_row(label, errors, spread))
    lines += _evidence(runs, entries, truth)
    if calibrated:
        lines += [
            "",
            f"Coverage error (coverage − α) at the paper's levels, {truth} tail, as"
            " trained and after conformal calibration:",
            "",
            "| method | " + " | ".join(_keys(PAPER_LEVELS)) + " |",
            "|" + " --- |" * (len(PAPER_LEVELS) + 1),
        ]
        for name, run_dir in calibrated.items():
            for e in entries(run_dir):
                label = name if e["variant"] is None else f"{name}+{e['variant']}"
                lines.append(
                    markdown_row(
                        label,
                        [e["coverage"].get(k, {}).get("error") for k in _keys(PAPER_LEVELS)],
                        "{:+.4f}",
                    )
                )
    return prepared.manifest["rows"]["train"], lines


def main(
    recordings: int,
    minutes: float,
    datasets: dict[str, str],
    truths: list[str],
    methods: list[str],
    tail: list[str],
    conformal: list[str],
    calibrate: list[str],
) -> str:
    table = {**METHODS, **OPTIONAL}
    unknown = [m for m in methods if m not in table]
    if unknown:
        raise SystemExit(f"unknown method(s) {unknown}; choose from {', '.join(table)}")
    chosen = {m: table[m] for m in methods}
    sections, rows = [], {}
    for truth in truths:
        with tempfile.TemporaryDirectory() as tmp_name:
            rows[truth], lines = _truth(
                Path(tmp_name),
                truth,
                recordings,
                minutes,
                datasets.get(truth),
                chosen,
                tail,
                conformal,
                calibrate,
            )
        sections += [
            "",
            f"**{truth.capitalize()} braking tail** ({rows[truth]:,} training rows)."
            " Quantile error to the oracle, mean |q̂ − q| (m/s²), and in brackets the"
            " same relative to the oracle's own spread mean |q_α − q_0.5| at the level"
            " (–: the model cannot give the level):",
            "",
            *lines,
        ]
    return "\n".join(
        [
            "Known-truth sets from the generator's two braking tails (docs/synthetic.md): `light`,"
            " today's law, and `heavy` (a GPD tail of shape 0.25 below the braking location, a"
            " friction limit at −9 m/s² that the 1e-5 quantile reaches in about half the states),"
            f" {recordings} recordings × {minutes:g} min each unless given. Each method"
            " trained once"
            f" per truth ({', '.join(f'`{m}`: ' + ' '.join(chosen[m]) for m in chosen)};"
            f" {' '.join(f'`{t}`' for t in tail) or 'default tail thresholds'}) and scored as"
            " trained (read off directly) and with each tail it fitted (+GPD: the tail fitted on"
            " the validation split); `dgp` read off is the light-tailed (Gaussian) extrapolation,"
            " and on the heavy truth the light law's exact quantiles are the best a light-tailed"
            " extrapolation can do."
            " Test split, override rows excluded. The calibrated runs: "
            f"{', '.join(conformal) or 'none'} with `calibrate=conformal`"
            f" {' '.join(f'`{c}`' for c in calibrate)}.",
            *sections,
        ]
    )


def _datasets(values: list[str]) -> dict[str, str]:
    pairs = dict(v.split("=", 1) for v in values if "=" in v)
    if len(pairs) != len(values) or not set(pairs) <= set(TRUTHS):
        raise SystemExit(f"--dataset takes TRUTH=DIR with TRUTH one of {', '.join(TRUTHS)}")
    return pairs


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--recordings", type=int, default=5)
    parser.add_argument("--minutes", type=float, default=15.0)
    parser.add_argument(
        "--dataset",
        nargs="*",
        default=[],
        help="TRUTH=DIR: a prepared dataset of that truth instead of generating",
    )
    parser.add_argument("--truths", nargs="*", default=list(TRUTHS), choices=TRUTHS)
    parser.add_argument(
        "--methods",
        nargs="*",
        default=list(METHODS),
        help=f"of METHODS, or of OPTIONAL: {', '.join(OPTIONAL)}",
    )
    parser.add_argument(
        "--tail",
        nargs="*",
        default=[],
        help="tail.* overrides of every run with a tail= (less data)",
    )
    parser.add_argument(
        "--conformal",
        nargs="*",
        default=CONFORMAL,
        help="methods also trained with calibrate=conformal",
    )
    parser.add_argument(
        "--calibrate",
        nargs="*",
        default=[],
        help="calibrate.* overrides (fewer than 999 calibration vehicles)",
    )
    args = parser.parse_args()
    with contextlib.redirect_stdout(sys.stderr):  # training logs are not the result
        result = main(
            args.recordings,
            args.minutes,
            _datasets(args.dataset),
            args.truths,
            args.methods,
            args.tail,
            args.conformal,
            args.calibrate,
        )
    print(result)

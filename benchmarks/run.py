"""``make bench``: run every benchmark and write their results to docs/benchmarks.md.

``python -m benchmarks.run prepare rollout`` re-runs only the named sections (by key)
and keeps the others' last results, which are stored per section in docs/bench/.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from tailq.runs import atomic_write_text, git_sha

ROOT = Path(__file__).resolve().parent.parent
QUICK = os.environ.get("BENCH_QUICK") == "1"  # a scaled-down pass to check that benches run

# (key, title, module, arguments, markdown output?) — each runs in its own process, in turn
BENCHES = [
    (
        "prepare",
        "prepare at highD scale vs a bare pyarrow read",
        "benchmarks.bench_prepare",
        ["--recordings", "2", "--minutes", "2", "--repeats", "1"]
        if QUICK
        else ["--recordings", "10", "--minutes", "15", "--repeats", "3"],
        True,
    ),
    (
        "models",
        "models: oracle ratios, AQF alpha sampling, throughput",
        "benchmarks.bench_models",
        [
            "--recordings",
            "1",
            "--minutes",
            "2",
            "--epochs",
            "2",
            "--methods",
            "QR",
            "DGP",
            "--no-sequential",
            "--no-lightgbm",
        ]
        if QUICK
        else [
            "--recordings",
            "5",
            "--minutes",
            "15",
            "--epochs",
            "30",
            "--patience",
            "4",
            "--methods",
            "QR",
            "DGP",
            "ANF-affine",
            "ANF-nlsq",
            "AQF-affine",
            "AQF-nlsq",
            "AQF-nlsq uniform",
            "AQF-nlsq tail",
            "AQF-nlsq x8",
            "--no-sequential",
            "--no-lightgbm",
        ],
        True,
    ),
    (
        "qr",
        "QR: batched vs sequential levels, variants, LightGBM peer",
        "benchmarks.bench_models",
        ["--recordings", "1", "--minutes", "2", "--epochs", "2", "--methods", "QR"]
        if QUICK
        else [
            "--recordings",
            "5",
            "--minutes",
            "15",
            "--epochs",
            "30",
            "--patience",
            "4",
            "--methods",
            "QR",
            "QR noncrossing",
            "QR 2 threads",
        ],
        True,
    ),
    (
        "training",
        "time to accuracy: training recipes against LightGBM",
        "benchmarks.bench_training",
        ["--recordings", "1", "--minutes", "2", "--methods", "QR-noncrossing"] if QUICK else [],
        True,
    ),
    (
        "outer",
        "the outer levels over trainer seeds: oracle ratios at 0.001 and 0.999, fit times",
        "benchmarks.bench_outer",
        ["--methods", "QR-noncrossing", "--seeds", "0"] if QUICK else [],
        True,
    ),
    (
        "scale",
        "at highD scale: prepare, training samples/s, projected reproduction",
        "benchmarks.bench_scale",
        ["--recordings", "1", "--minutes", "1"] if QUICK else [],
        True,
    ),
    (
        "extreme",
        "extreme levels on a light and a heavy braking tail: GPD tails, conformal calibration",
        "benchmarks.bench_extreme",
        [
            "--recordings",
            "2",
            "--minutes",
            "3",
            "--methods",
            "qr",
            "dgp",
            "--tail",
            "tail.lower=0.01",
            "tail.upper=0.99",
            "tail.inner=0.05",
            "tail.min_exceedances=10",
            # 162 calibration vehicles: too few for 0.001 / 0.999 one score a vehicle
            "--conformal",
            "qr",
            "dgp",
            "--calibrate",
            "calibrate.unit=row",
        ]
        if QUICK
        else [],
        True,
    ),
    (
        "couplings",
        "flow transformers: NLSQ vs spline, 1D and 2D",
        "benchmarks.bench_couplings",
        ["--recordings", "1", "--minutes", "2", "--epochs", "1", "--methods", "ANF-spline"]
        if QUICK
        else [],
        True,
    ),
    (
        "evaluate",
        "evaluate: 1 M rows x 9 levels x 6 models",
        "benchmarks.bench_evaluate",
        ["--rows", "100000", "--real-rows", "10000", "--repeats", "1"]
        if QUICK
        else ["--real-rows", "1000000", "--repeats", "1"],
        True,
    ),
    (
        "api",
        "tailq.load: Run.quantiles from a DataFrame vs the bare tensor call",
        "benchmarks.bench_api",
        ["--rows", "100000", "--repeats", "1"] if QUICK else [],
        True,
    ),
    (
        "safety",
        "an ACC under test among learned tail drivers",
        "benchmarks.bench_safety",
        ["--recordings", "1", "--minutes", "2", "--scenarios", "5", "--samples", "2"]
        if QUICK
        else [],
        True,
    ),
    (
        "risk",
        "tailq risk: importance sampling vs plain Monte Carlo, acceleration factors",
        "benchmarks.bench_risk",
        [
            "--recordings",
            "1",
            "--minutes",
            "2",
            "--methods",
            "qr",
            "--scenarios",
            "3",
            "--ce-rollouts",
            "100",
            "--stages",
            "6",
            "--rollouts",
            "300",
            "--plain",
            "2000",
            "--seeds",
            "3",
            "--rollouts-check",
            "200",
            "--rhos",
            "0",
            "0.9",
        ]
        if QUICK
        else [],
        True,
    ),
    (
        "levels",
        "the level a final position reaches: constant α vs α processes",
        "benchmarks.bench_levels",
        ["--recordings", "1", "--minutes", "2", "--scenarios", "5", "--samples", "4"]
        if QUICK
        else [],
        True,
    ),
    (
        "deploy",
        "learned drivers in highway-env; the exported model in onnxruntime",
        "benchmarks.bench_deploy",
        ["--minutes", "1", "--steps", "30", "--repeats", "1"] if QUICK else [],
        True,
    ),
    (
        "cli",
        "the CLI's start: --help and a config error vs importing hydra",
        "benchmarks.bench_cli",
        ["--repeats", "1"] if QUICK else [],
        True,
    ),
    (
        "rollout",
        "rollout engines: highway-env vs batched",
        "benchmarks.bench_rollout",
        [
            "--scenarios",
            "5",
            "--repeats",
            "1",
            "--platoon-rollouts",
            "200",
            "--highway-rollouts",
            "2",
        ]
        if QUICK
        else [],
        False,
    ),
]


SECTIONS = ROOT / "docs" / "bench"


def main(only: list[str]) -> int:
    sections = [
        "# Benchmarks",
        "",
        f"Made by `make bench` (`python -m benchmarks.run`) on {time.strftime('%Y-%m-%d')},"
        f" tailq {git_sha()}, Python {platform.python_version()}, {os.cpu_count()} cores."
        " The machine is shared and noisy: compare ratios measured side by side in one run,"
        " not absolute times across runs.",
    ]
    summary = SECTIONS / "summary.md"  # targets vs measured, written by hand from the sections
    if summary.is_file():
        sections += ["", summary.read_text().strip()]
    for key, title, module, args, markdown in BENCHES:
        stored = SECTIONS / f"{key}.md"
        if only and key not in only:
            if stored.is_file():
                sections += ["", stored.read_text().strip()]
            continue
        command = " ".join([f"python -m {module}", *(f"'{a}'" if " " in a else a for a in args)])
        print(f"== {title}: {command}", flush=True)
        start = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True
        )
        if proc.returncode != 0:
            print(proc.stdout[-3000:], proc.stderr[-3000:], file=sys.stderr)
            return proc.returncode
        body = proc.stdout.strip()
        if not markdown:
            body = f"```\n{body}\n```"
        section = "\n".join(
            [
                f"## {title}",
                "",
                f"`{command}` ({time.perf_counter() - start:.0f} s,"
                f" {time.strftime('%Y-%m-%d %H:%M')}, tailq {git_sha()})",
                "",
                body,
            ]
        )
        if not QUICK:
            atomic_write_text(stored, section + "\n")
        sections += ["", section]
        print(body, flush=True)
    if not QUICK:
        atomic_write_text(ROOT / "docs" / "benchmarks.md", "\n".join(sections) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Benchmark of the CLI's start: ``tailq train --help`` and a config error against importing
hydra and omegaconf, each a fresh interpreter, side by side."""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["COMMANDS", "timings", "main"]

ROOT = Path(__file__).resolve().parent.parent
NO_CACHE = "/dev/null/tailq-cache"  # an unwritable cache: every help is rendered anew
# label -> the interpreter's arguments and the help cache it runs with (None: a warm one,
# filled before the timed rounds); the first is the yardstick
COMMANDS = {
    "python -c 'import hydra, omegaconf'": (["-c", "import hydra, omegaconf"], None),
    "tailq train --help (cached)": (["-m", "tailq", "train", "--help"], None),
    "tailq train --help (rendered: first call)": (["-m", "tailq", "train", "--help"], NO_CACHE),
    "tailq train trainer.epochs=abc": (["-m", "tailq", "train", "trainer.epochs=abc"], None),
    "tailq train model=foo": (["-m", "tailq", "train", "model=foo"], None),
}


def _run(tree: Path, label: str, cache: str) -> float:
    args, own_cache = COMMANDS[label]
    env = {**os.environ, "PYTHONPATH": str(tree), "TAILQ_CACHE_DIR": own_cache or cache}
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, *args],
        env=env,
        cwd=tree,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        check=False,
    )
    return time.perf_counter() - start


def timings(trees: dict[str, Path], repeats: int) -> dict[tuple[str, str], float]:
    """Median wall seconds of each command with each source tree on ``PYTHONPATH``,
    interleaved round by round, so that the shared machine's load hits all alike."""
    times: dict[tuple[str, str], list[float]] = {
        (tree, label): [] for tree in trees for label in COMMANDS
    }
    with tempfile.TemporaryDirectory() as cache:
        for tree, label in times:  # the warm cache's first fill, untimed
            _run(trees[tree], label, cache)
        for _ in range(repeats):
            for (tree, label), runs in times.items():
                runs.append(_run(trees[tree], label, cache))
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--compare",
        type=Path,
        default=None,
        help="another source tree of tailq (e.g. an older commit), timed beside",
    )
    args = parser.parse_args(argv)
    trees = {"this tree": ROOT}
    if args.compare is not None:
        trees[f"`{args.compare}`"] = args.compare.resolve()
    medians = timings(trees, args.repeats)
    yardstick = next(iter(COMMANDS))
    print(
        f"### Start of the CLI, medians of {args.repeats} interleaved runs, each a fresh"
        " interpreter (goal: at most 1.5x the import of hydra and omegaconf)"
    )
    print()
    print("| tailq | command | seconds | vs import hydra, omegaconf |")
    print("| --- | --- | ---: | ---: |")
    for tree in trees:
        base = medians[(tree, yardstick)]
        for label in COMMANDS:
            print(
                f"| {tree} | `{label}` | {medians[(tree, label)]:.2f}"
                f" | {medians[(tree, label)] / base:.1f}x |"
            )


if __name__ == "__main__":
    main()

"""The ``tailq`` command: one Hydra task per subcommand, each with its own primary config."""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

from tailq.errors import TailqError

__all__ = ["SUBCOMMANDS", "conf_dir", "main"]

# name -> one-line help; the task lives in ``tailq.<name>.run`` and its config in conf/<name>.yaml
SUBCOMMANDS: dict[str, str] = {
    "synth": "write known-truth recordings in the highD format",
    "prepare": "turn highD-format recordings into a versioned state->action dataset",
    "train": "fit a quantile model (QR, DGP, ANF, AQF) on a prepared dataset",
    "evaluate": "score trained runs on a test split: pinball, coverage, oracle ratio, CIs",
    "report": "side-by-side tables and figures of several runs or evaluations",
    "rollout": "closed-loop vehicle-following rollouts of trained models in highway-env",
}


def conf_dir() -> Path:
    """The directory of the primary configs (``TAILQ_CONF`` overrides the checkout's ``conf/``)."""
    return Path(os.environ.get("TAILQ_CONF", Path(__file__).resolve().parent.parent / "conf"))


def _usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = [
        "usage: tailq <subcommand> [hydra overrides] [-m|--multirun] [--help]",
        "",
        "subcommands:",
        *(f"  {name.ljust(width)}  {help_}" for name, help_ in SUBCOMMANDS.items()),
        "",
        "Each subcommand prints `output: <path>` as its last stdout line.",
        "`tailq <subcommand> --help` shows its configuration and config groups.",
    ]
    return "\n".join(lines)


def _task(name: str):
    module = importlib.import_module(f"tailq.{name}")

    def task(cfg) -> None:
        try:
            path = module.run(cfg)
        except TailqError as err:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(err.exit_code)
        print(f"output: {path}", flush=True)

    return task


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tailq`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"error: unknown subcommand {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    import hydra

    sys.argv = [f"tailq {name}", *rest]
    hydra.main(config_path=str(conf_dir()), config_name=name, version_base="1.3")(_task(name))()
    return 0


if __name__ == "__main__":
    sys.exit(main())

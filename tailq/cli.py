"""The ``tailq`` command: one Hydra task per subcommand, each with its own primary config."""

from __future__ import annotations

import contextlib
import importlib
import os
import shlex
import signal
import sys
import threading
import traceback
from typing import NamedTuple

from tailq.errors import Interrupted, TailqError, Terminated, user_message
from tailq.runs import COMMAND_ENV

__all__ = ["Subcommand", "SUBCOMMANDS", "main"]


class Subcommand(NamedTuple):
    module: str  # the task is ``<module>.run(cfg)``, defined there, imported only when it runs
    help: str  # one line for ``tailq --help``


# name -> its task and help; its config is conf/<name>.yaml
SUBCOMMANDS: dict[str, Subcommand] = {
    "synth": Subcommand("tailq.synth", "write known-truth recordings in the highD or NGSIM format"),
    "prepare": Subcommand(
        "tailq.prepare", "turn highD or NGSIM recordings into a versioned state->action dataset"
    ),
    "train": Subcommand(
        "tailq.train", "fit a quantile model (QR, DGP, ANF, AQF) on a prepared dataset"
    ),
    "evaluate": Subcommand(
        "tailq.evaluation.evaluate",
        "score trained runs on a test split: pinball, coverage, oracle ratio, CIs",
    ),
    "report": Subcommand(
        "tailq.evaluation.report", "side-by-side tables and figures of several runs or evaluations"
    ),
    "rollout": Subcommand(
        "tailq.rollout.task",
        "closed-loop vehicle-following rollouts of trained models in highway-env",
    ),
    "risk": Subcommand(
        "tailq.risk.task",
        "collision probability of a vehicle under test among naturalistic learned drivers",
    ),
    "export": Subcommand("tailq.export", "a run's quantile function as ONNX or TorchScript"),
}
EXIT_USER, EXIT_INTERRUPT, EXIT_TERMINATED = 2, 130, 128 + signal.SIGTERM
_main_pid = os.getpid()
_terminated: list[int] = []  # non-empty once SIGTERM came: the exit code is 143, not 130


def _on_sigterm(signum: int, frame: object) -> None:
    """SIGTERM as a KeyboardInterrupt, so that it runs the cleanup Ctrl-C runs."""
    if os.getpid() != _main_pid:  # a forked worker: die as SIGTERM would have it
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)
        return
    _terminated.append(os.getpid())
    raise Terminated


def _usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = [
        "usage: tailq <subcommand> [hydra overrides] [-m|--multirun] [--help]",
        "       tailq --version | --shell-completion install=bash",
        "",
        "subcommands:",
        *(f"  {name.ljust(width)}  {sub.help}" for name, sub in SUBCOMMANDS.items()),
        "",
        "Each subcommand prints `output: <path>` as its last stdout line.",
        "`tailq <subcommand> --help` shows its configuration and config groups;",
        "`tailq <subcommand> --cfg job` prints every setting with its value.",
    ]
    return "\n".join(lines)


def _complete_subcommand() -> str | None:
    """Shell completion: answers ``tailq <TAB>`` itself (None), or returns the subcommand
    whose config Hydra should complete the rest of the line from.

    Hydra completes a program's overrides from ``COMP_LINE``; tailq's first word picks the
    config, so it is stripped before Hydra sees the line.
    """
    line = os.environ.get("COMP_LINE", "")
    words = line.split()
    completing_first = (
        len(words) == 1 and line.endswith(" ") or (len(words) == 2 and not line.endswith(" "))
    )
    if completing_first or len(words) < 2 or words[1] not in SUBCOMMANDS:
        prefix = words[1] if len(words) == 2 and not line.endswith(" ") else ""
        print(" ".join(n for n in SUBCOMMANDS if n.startswith(prefix)))
        return None
    os.environ["COMP_LINE"] = shlex.join([words[0], *words[2:]]) + (
        " " if line.endswith(" ") else ""
    )
    os.environ["COMP_POINT"] = str(len(os.environ["COMP_LINE"]))
    return words[1]


def _require_set(cfg) -> None:
    """A mandatory value left unset (``tailq rollout`` without ``run=``) fails here, as the
    task would on reading it, but before the task's imports."""
    from omegaconf import OmegaConf

    for key in sorted(OmegaConf.missing_keys(cfg)):
        OmegaConf.select(cfg, key, throw_on_missing=True)


def _set_threads(cfg) -> None:
    """``threads=N`` of evaluate, report and rollout: torch's intra-op threads, set once for
    the task (train sets its ``trainer.threads`` itself)."""
    if cfg.get("threads") is not None:
        import torch

        torch.set_num_threads(int(cfg.threads))


def _task(name: str):
    def task(cfg) -> None:
        from tailq import logs, sweep, validate

        with logs.capture() as log:
            with sweep.job(cfg) as job:
                validate.check(cfg)  # the one place config values are range-checked
                _require_set(cfg)
                # the task (torch, highway-env) only for a valid config: --help and config
                # errors stay as quick as composing the config
                module = importlib.import_module(SUBCOMMANDS[name].module)
                _set_threads(cfg)
                job.output = module.run(cfg)
            if job.output is not None:
                print(f"output: {job.output}", flush=True)
                log.keep_in(job.output)

    return task


def _check_flags(name: str, rest: list[str]) -> None:
    """Hydra's flags parsed up front, so that a misplaced or unknown flag is one line (argparse
    would print its whole usage)."""
    from hydra._internal.utils import get_args_parser

    parser = get_args_parser()

    def fail(message: str) -> None:
        raise TailqError(
            f"{message} (flags such as -m go before the overrides:"
            f" tailq {name} -m key=a,b; see tailq {name} --help)"
        )

    parser.error = fail  # type: ignore[method-assign]
    parser.parse_args(rest)


@contextlib.contextmanager
def _without_mode_probe(rest: list[str]):
    """Hydra 1.3 composes the whole config once only to read ``hydra.mode``, then again to
    run. No tailq config sets ``hydra.mode`` (a test checks every primary), so unless an
    override does, the probe's answer is None (the -m flag decides) and it is skipped: a
    config error or a run's start composes once, not twice."""
    if any(arg.lstrip("+").startswith("hydra.mode") for arg in rest):
        yield
        return
    from hydra._internal.hydra import Hydra

    probe = Hydra.get_mode
    Hydra.get_mode = lambda self, config_name, overrides: None  # type: ignore[method-assign]
    try:
        yield
    finally:
        Hydra.get_mode = probe  # type: ignore[method-assign]


def _help(name: str, rest: list[str]) -> str:
    """tailq's own help (Hydra's lists every internal group, and lists them slowly: it
    copies the config store once per group, ~8 s), from the cache where it was rendered
    before from the same sources and arguments: rendering composes the config, which takes
    as long as importing Hydra."""
    from tailq import helpcache

    cache_key = helpcache.key(name, rest)
    text = helpcache.read(cache_key) if cache_key else None
    if text is None:
        from tailq import config, helptext

        config.register(name)
        _check_flags(name, rest)
        overrides = [a for a in rest if not a.startswith("-")]
        text = helptext.render(name, SUBCOMMANDS[name].help, overrides)
        if cache_key:
            helpcache.write(cache_key, text)
    return text


def _hydra(name: str, rest: list[str]) -> int:
    if "--help" in rest or "-h" in rest:
        print(_help(name, rest))
        return 0
    import hydra

    from tailq import config, sweep

    config.register(name)
    _check_flags(name, rest)
    # Hydra's own error printing is several lines and exit 1: let its errors reach this
    # function, which prints one line and exits 2.
    os.environ["HYDRA_FULL_ERROR"] = "1"
    # argv[0] names the program for Hydra's --help and --shell-completion install.
    sys.argv = ["tailq", *rest]
    # the command as typed, for the provenance of every process of the run (sweep jobs too)
    os.environ[COMMAND_ENV] = shlex.join(["tailq", name, *rest])
    try:
        with _without_mode_probe(rest):
            hydra.main(config_path=str(config.CONF_DIR), config_name=name, version_base="1.3")(
                _task(name)
            )()
    except KeyboardInterrupt:
        sweep.abandon(interrupted=True)
        raise
    except Exception:
        sweep.abandon(interrupted=False)
        raise
    finally:
        os.environ.pop(COMMAND_ENV, None)
    sweep.raise_pending()
    return sweep.exit_code()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tailq`` console script and of ``python -m tailq``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("--version", "-V"):
        from tailq import __version__

        print(f"tailq {__version__}")
        return 0
    if argv[0] in ("-sc", "--shell-completion"):
        # install/uninstall print a script that registers `tailq`; any config will do
        name = "train"
        if any(a.startswith("query=") for a in argv[1:]):
            name = _complete_subcommand()
            if name is None:
                return 0
        argv = [name, *argv]
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"error: unknown subcommand {name!r}\n\n{_usage()}", file=sys.stderr)
        return EXIT_USER
    _terminated.clear()
    handled = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if handled else None
    try:
        return _hydra(name, rest)
    except KeyboardInterrupt as err:
        how = "terminated (SIGTERM)" if _terminated else "interrupted"
        message = (
            err.args[0]
            if err.args
            else (f"{how}; completed outputs are kept, unfinished ones removed")
        )
        print(f"error: {message}", file=sys.stderr)
        return EXIT_TERMINATED if _terminated else EXIT_INTERRUPT
    except Exception as err:
        message = user_message(err)
        if message is None or os.environ.get("TAILQ_TRACEBACK") == "1":
            traceback.print_exc()  # a bug in tailq: the traceback is the bug report
            return 1
        print(f"error: {message}", file=sys.stderr)
        if isinstance(err, Interrupted) and _terminated:
            return EXIT_TERMINATED
        return err.exit_code if isinstance(err, TailqError) else EXIT_USER
    finally:
        if handled:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())

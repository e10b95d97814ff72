"""Versioned run directories, atomic writes and provenance (git SHA, command, versions, hashes)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import platform
import re
import secrets
import shlex
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tailq.validate import rule, writable_dir

__all__ = [
    "PathsConfig",
    "is_run",
    "read_summary",
    "new_run_dir",
    "atomic_dir",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "json_safe",
    "git_sha",
    "sha256_file",
    "provenance",
    "package_versions",
    "PACKAGES",
    "COMMAND_ENV",
    "umask_mode",
    "read_json",
    "read_yaml",
    "discard_on_failure",
    "remove_stale_temps",
    "fsync_dir",
    "make_dirs",
    "remove_tree",
    "aside_path",
]

_HOST = "".join(c if c.isalnum() else "_" for c in socket.gethostname())[:40] or "host"
# .<name>.<host>.<pid>.<random>.tmp: a temp whose writer has died is known by its pid
_TEMP = re.compile(r"^\..+\.(?P<host>[A-Za-z0-9_]+)\.(?P<pid>\d+)\.[^.]+\.tmp$")


@dataclass
class PathsConfig:
    """The ``paths`` section of every subcommand's config: where runs, datasets and caches go."""

    root: str = field(default="outputs", metadata=rule(writable_dir))  # <root>/<sub>/<run>
    prepared: str = "${paths.root}/prepared"  # one directory per content fingerprint
    cache: str = "${paths.root}/cache"  # generated known-truth recordings


def _temp_path(directory: Path, name: str) -> Path:
    """A fresh temporary sibling for ``name``, named before it is created: an interrupt that
    lands right after the creation still finds the name to remove (``tempfile.mkstemp`` would
    create it before the caller knows it)."""
    return directory / f".{name}.{_HOST}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def aside_path(path: str | Path) -> Path:
    """A fresh sibling name to move ``path`` aside to before deleting it: a temp's name, so
    that if it cannot be deleted now, a later run removes it once this process is gone."""
    path = Path(path)
    return _temp_path(path.parent, path.name)


def remove_tree(path: str | Path) -> bool:
    """Delete the directory ``path``, making its read-only folders writable if that is what
    stops it; True when it is gone."""
    path = Path(path)
    try:
        shutil.rmtree(path)
    except FileNotFoundError:
        pass
    except OSError:
        for folder, _, _ in os.walk(path):
            with contextlib.suppress(OSError):
                os.chmod(folder, 0o700)
        shutil.rmtree(path, ignore_errors=True)
    return not os.path.lexists(path)


def make_dirs(directory: str | Path) -> Path:
    """``mkdir -p directory``, or a :class:`TailqError` naming the component that is in the
    way: a file, or a symlink to nothing (``mkdir`` would only say "File exists")."""
    from tailq.errors import TailqError

    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        for part in (*reversed(directory.parents), directory):
            if part.is_symlink() and not part.exists():
                raise TailqError(
                    f"{part}: a symlink to {os.readlink(part)}, which does not"
                    " exist; create its target or remove the link"
                ) from None
            if part.exists() and not part.is_dir():
                raise TailqError(f"{part}: a file, not a directory") from None
        raise
    return directory


def remove_stale_temps(directory: str | Path) -> int:
    """Remove the temp files and folders a killed tailq process left in ``directory`` (only
    this host's, whose pid is gone); returns how many.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (d / f".last.pt.{_HOST}.999999999.ab12.tmp").write_bytes(b"")
        >>> remove_stale_temps(d), list(d.iterdir())
        (1, [])
    """
    removed = 0
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return 0
    for entry in entries:
        m = _TEMP.match(entry.name)
        if m is None or m["host"] != _HOST or _alive(int(m["pid"])):
            continue
        with contextlib.suppress(FileNotFoundError):
            if entry.is_dir(follow_symlinks=False):
                remove_tree(entry.path)
            else:
                os.unlink(entry.path)
            removed += 1
    return removed


def fsync_dir(directory: str | Path) -> None:
    """Flush a directory's entries (a rename into it) to disk."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def discard_on_failure(
    path: str | Path, keep: Callable[[], bool] = lambda: False
) -> Iterator[Path]:
    """Remove the new directory ``path`` if the block fails (an error, Ctrl-C), unless
    ``keep()`` says what it holds is worth keeping (a resumable checkpoint)."""
    path = Path(path)
    try:
        yield path
    except BaseException:
        if not keep():
            shutil.rmtree(path, ignore_errors=True)
        raise


def umask_mode(directory: bool = False) -> int:
    """The mode ``open``/``mkdir`` would give a new file (0o666) or directory (0o777) under the
    user's umask; ``tempfile`` makes 0o600 / 0o700, too private for a shared cluster.

    Example:
        >>> old = os.umask(0o022); mode = umask_mode(); _ = os.umask(old); oct(mode)
        '0o644'
    """
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def new_run_dir(root: str | Path, kind: str, tag: str) -> Path:
    """Create a fresh directory ``root/kind/<timestamp>-<tag>-<k>``; never reuses one.

    ``os.mkdir`` is atomic, so two concurrent runs (a Hydra sweep) can never share a directory.
    """
    parent = make_dirs(Path(root) / kind)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    safe_tag = "".join(c if c.isalnum() or c in "-_." else "_" for c in tag)[:80]  # Hydra-safe
    for k in range(10_000):
        path = parent / f"{stamp}-{safe_tag}-{k}"
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise RuntimeError(f"could not create a new run directory under {parent}")


@contextlib.contextmanager
def atomic_dir(final: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling directory that is renamed to ``final`` only on success.

    An exception (or an interrupt) removes the temporary directory and the parents this call
    created, so ``final`` is either complete or absent. Meant for content-addressed directories:
    if another process renamed an identical ``final`` into place first, that one is kept.
    """
    final = Path(final)
    created = [p for p in (final.parent, *final.parent.parents) if not p.exists()]
    make_dirs(final.parent)
    remove_stale_temps(final.parent)
    tmp = _temp_path(final.parent, final.name)
    try:
        tmp.mkdir()
        os.chmod(tmp, umask_mode(directory=True))
        yield tmp
        try:
            os.replace(tmp, final)
            fsync_dir(final.parent)
        except OSError:
            if not final.is_dir():
                raise
            # A concurrent writer of the same content-addressed directory finished first.
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for parent in created:  # innermost first; a directory someone else filled stays
            with contextlib.suppress(OSError):
                parent.rmdir()
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path.parent)
    tmp = _temp_path(path.parent, path.name)
    try:
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb") as f:
            os.fchmod(f.fileno(), umask_mode())
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 ``text`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented, key-sorted JSON atomically.

    Example:
        >>> import tempfile, pathlib
        >>> p = atomic_write_json(pathlib.Path(tempfile.mkdtemp()) / "a.json", {"b": 1, "a": 2})
        >>> p.read_text()
        '{\\n  "a": 2,\\n  "b": 1\\n}\\n'
    """
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def json_safe(obj: Any) -> Any:
    """``obj`` for strict JSON: NaN and infinities become None, numpy scalars Python ones.

    Example:
        >>> import numpy as np
        >>> json_safe({"a": [float("nan"), np.float32(0.5)], "b": (np.int64(3), np.bool_(True))})
        {'a': [None, 0.5], 'b': [3, True]}
    """
    import numpy as np  # here: the CLI reads COMMAND_ENV from this module before any task

    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def is_run(path: Path) -> bool:
    """Whether ``path`` is a training run directory (it holds summary.json and model.pt)."""
    return (path / "summary.json").is_file() and (path / "model.pt").is_file()


def read_summary(run: str | Path) -> dict:
    """The ``summary.json`` of a training run directory (one holding it and ``model.pt``)."""
    from tailq.errors import TailqError

    run = Path(run)
    if not is_run(run):
        raise TailqError(
            f"{run}: not a training run (needs summary.json and model.pt);"
            " pass the output directory of `tailq train`"
        )
    return read_json(run / "summary.json", "training summary")


def read_json(path: str | Path, what: str) -> dict[str, Any]:
    """A JSON object file written by tailq (``what`` names it in the error), or a
    :class:`TailqError` saying why it cannot be used: missing, unreadable, not JSON, not an
    object.

    Example:
        >>> import tempfile, pathlib
        >>> bad = pathlib.Path(tempfile.mkdtemp()) / "summary.json"
        >>> _ = bad.write_text("[1, 2")
        >>> try:
        ...     read_json(bad, "training summary")
        ... except Exception as err:
        ...     print(str(err).split(": ", 1)[1])
        not a valid training summary (JSON: Expecting ',' delimiter: line 1 column 6 (char 5))
    """
    from tailq.errors import TailqError

    path = Path(path)
    try:
        obj = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise TailqError(f"{path}: missing {what}") from None
    except UnicodeDecodeError as err:
        raise TailqError(f"{path}: not a valid {what} (not UTF-8: {err.reason})") from None
    except json.JSONDecodeError as err:
        raise TailqError(f"{path}: not a valid {what} (JSON: {err})") from None
    if not isinstance(obj, dict):
        raise TailqError(f"{path}: not a valid {what} (a JSON object is expected)")
    return obj


def read_yaml(path: str | Path, what: str, required: tuple[str, ...] = ()) -> Any:
    """A YAML mapping file written by tailq (``what`` names it in the error) as a DictConfig
    holding the dotted keys ``required``, or a :class:`TailqError` saying why it cannot be
    used: missing, not UTF-8, not YAML, not a mapping, cut short.

    Example:
        >>> import tempfile, pathlib
        >>> bad = pathlib.Path(tempfile.mkdtemp()) / "config.yaml"
        >>> _ = bad.write_text("model:\\n  kind: qr\\n")
        >>> try:
        ...     read_yaml(bad, "run config", ("model.kind", "trainer"))
        ... except Exception as err:
        ...     print(str(err).split(": ", 1)[1])
        not a valid run config (no trainer: cut short?)
    """
    import yaml
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from tailq.errors import TailqError, describe_yaml_error

    path = Path(path)
    try:
        cfg = OmegaConf.load(path)  # its YAML loader reads 1e-3 as a float
    except FileNotFoundError:
        raise TailqError(f"{path}: missing {what}") from None
    except UnicodeDecodeError as err:
        raise TailqError(f"{path}: not a valid {what} (not UTF-8: {err.reason})") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)  # names the file as it was opened
        why = describe_yaml_error(err).removeprefix(f"{mark.name}: " if mark else "")
        raise TailqError(f"{path}: not a valid {what} ({why})") from None
    except (OmegaConfBaseException, ValueError, TypeError) as err:  # a scalar, odd keys
        raise TailqError(f"{path}: not a valid {what} ({type(err).__name__})") from None
    if not isinstance(cfg, DictConfig):
        raise TailqError(f"{path}: not a valid {what} (a YAML mapping is expected)")
    missing = [k for k in required if OmegaConf.select(cfg, k, default=_ABSENT) is _ABSENT]
    if missing:
        raise TailqError(f"{path}: not a valid {what} (no {', '.join(missing)}: cut short?)")
    return cfg


_ABSENT = object()


def git_sha() -> str | None:
    """The SHA of the tailq checkout's HEAD (``+dirty`` if modified), or None outside git."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
        )
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file, read in chunks so memory stays bounded."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


COMMAND_ENV = "TAILQ_COMMAND"  # the CLI's command line, for every process of its run
# the distributions whose behaviour a run's numbers depend on; read from their metadata, not
# imported (provenance of a synth or prepare run must not import torch)
PACKAGES = (
    "torch",
    "numpy",
    "pandas",
    "pyarrow",
    "hydra-core",
    "omegaconf",
    "highway-env",
    "gymnasium",
)


def package_versions() -> dict[str, str | None]:
    """The Python version and the installed version of each of :data:`PACKAGES` (None where
    it is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    return versions


def _overrides() -> list[str] | None:
    """The Hydra overrides of this job (a sweep job's own), or None outside a Hydra run."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    return list(HydraConfig.get().overrides.task)


def provenance() -> dict[str, Any]:
    """tailq version, git SHA, creation time, the command line (``argv``: the ``tailq``
    command, or this process's outside the CLI), the Hydra ``overrides`` and the package
    versions, stamped into every manifest and run."""
    from tailq import __version__

    command = os.environ.get(COMMAND_ENV)
    return {
        "tailq_version": __version__,
        "git_sha": git_sha(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "argv": shlex.split(command) if command else list(sys.argv),
        "overrides": _overrides(),
        "packages": package_versions(),
    }

"""A cache of rendered ``--help`` texts, keyed by everything a help text is rendered from."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

__all__ = ["ENV", "KEEP", "cache_dir", "fingerprint", "key", "read", "write"]

ENV = "TAILQ_CACHE_DIR"  # where the texts go; default $XDG_CACHE_HOME/tailq or ~/.cache/tailq
KEEP = 64  # texts kept; the least recently written beyond it are removed
_PACKAGE = Path(__file__).resolve().parent
# Modules whose import means code may have registered formats, models or writers in this
# process (a script calling tailq.cli.main): its help is rendered, never read from the cache.
_REGISTRIES = (
    "tailq.config",
    "tailq.data.formats.registry",
    "tailq.data.synthetic.writers",
    "tailq.models.registry",
    "tailq.models.transforms",
)


def cache_dir() -> Path:
    """The cache's directory: :data:`ENV`, else ``$XDG_CACHE_HOME/tailq``, else
    ``~/.cache/tailq``."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "tailq"


def fingerprint(root: Path) -> str:
    """A digest of the name, size and modification time of every ``.py`` and ``.yaml`` file
    under ``root``: the schemas (with the comments the help prints) and the configs.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> _ = (root / "a.yaml").write_text("x: 1")
        >>> before = fingerprint(root)
        >>> _ = (root / "a.yaml").write_text("x: 12")
        >>> fingerprint(root) == before
        False
    """
    digest = hashlib.sha256()
    for path in sorted(p for suffix in ("*.py", "*.yaml") for p in root.rglob(suffix)):
        stat = path.stat()
        digest.update(f"{path.relative_to(root)}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def key(name: str, argv: list[str]) -> str | None:
    """The cache key of ``tailq <name> <argv>``, or None where the help must be rendered:
    with plug-ins, or after registrations in this process, whose schemas and options live in
    code outside tailq's tree."""
    from tailq import __version__
    from tailq.plugins import plugins

    if any(module in sys.modules for module in _REGISTRIES) or plugins():
        return None
    text = "\0".join([__version__, fingerprint(_PACKAGE), name, *argv])
    return hashlib.sha256(text.encode()).hexdigest()


def read(cache_key: str) -> str | None:
    """The cached text, or None (not cached, or unreadable: the help is rendered anew)."""
    try:
        return (cache_dir() / f"help-{cache_key}.txt").read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None


def write(cache_key: str, text: str) -> None:
    """Cache ``text`` atomically and keep the :data:`KEEP` newest; a cache that cannot be
    written (read-only home, full disk) is skipped: it only saves time."""
    from tailq.runs import atomic_write_text

    directory = cache_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        atomic_write_text(directory / f"help-{cache_key}.txt", text)
        texts = sorted(directory.glob("help-*.txt"), key=lambda p: p.stat().st_mtime_ns)
        for stale in texts[:-KEEP]:
            stale.unlink(missing_ok=True)
    except OSError:
        return

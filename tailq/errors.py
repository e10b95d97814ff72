"""User-facing errors: printed as one clear message, exit code 2, no traceback."""

from __future__ import annotations

__all__ = ["TailqError", "InputError"]


class TailqError(Exception):
    """An error caused by the user's input or configuration, not by a bug in tailq."""

    exit_code = 2


class InputError(TailqError):
    """Malformed input data, located by file, column and row.

    Example:
        >>> str(InputError("bad number", file="01_tracks.csv", column="x", row=7))
        '01_tracks.csv: column x, row 7: bad number'
    """

    def __init__(
        self, message: str, *, file: str | None = None, column: str | None = None,
        row: int | None = None,
    ) -> None:
        where = [part for part in (
            file,
            f"column {column}" if column is not None else None,
            f"row {row}" if row is not None else None,
        ) if part]
        head = ""
        if where:
            head = where[0] + (": " + ", ".join(where[1:]) if len(where) > 1 else "") + ": "
        super().__init__(head + message)
        self.file, self.column, self.row = file, column, row

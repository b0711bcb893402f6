"""Errors a user can act on. The CLI prints each as one line and exits with code 2."""

from __future__ import annotations


def short_repr(value: object, limit: int = 40) -> str:
    """``repr(value)`` cut to ``limit`` characters (with "..."), for one-line messages."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


class DlirlError(Exception):
    """Base of every error caused by the user's input (files, flags, configs, models)."""


class DataFormatError(DlirlError):
    """A raw or canonical data file does not have the expected layout or values."""

    def __init__(
        self,
        message: str,
        *,
        file: object | None = None,
        column: str | None = None,
        row: int | None = None,
    ) -> None:
        self.file = None if file is None else str(file)
        self.column = column
        self.row = row
        where = []
        if self.file is not None:
            where.append(self.file)
        if column is not None:
            where.append(f"column {column!r}")
        if row is not None:
            where.append(f"row {row}")
        super().__init__(f"{': '.join([', '.join(where)] if where else [])}{': ' if where else ''}{message}")


class ConfigError(DlirlError):
    """A configuration file or command-line value is invalid; names the key."""


class SchemaError(DlirlError):
    """A model and a dataset (or two models) disagree on the feature schema."""


class ModelFileError(DlirlError):
    """A model file is missing, corrupt, foreign or of the wrong kind."""


class ExternalToolError(DlirlError):
    """An external program (SUMO, netconvert) is missing or failed; carries its message."""

"""Errors raised on bad input.

Every error about input data names the file, the field and the offending value, so that the
CLI can print one line that tells the user exactly what to fix.
"""

from __future__ import annotations

import tokenize
import zipfile
import zlib
from pathlib import Path

#: what reading a damaged ``.npy`` / ``.npz`` with numpy raises besides OSError and ValueError: a
#: broken zip, a truncated stream, and numpy's parse of a garbled array header (ast, then tokenize)
NPY_READ_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile,
                                                    zlib.error, SyntaxError, tokenize.TokenError)


class DiffplanError(Exception):
    """Base class of the errors the CLI reports as one line without a traceback."""


class DataError(DiffplanError):
    """Bad input data: ``file: field=value: reason``."""

    def __init__(self, path: str | Path, field: str, value: object, reason: str) -> None:
        self.path = str(path)
        self.field = field
        self.value = value
        self.reason = reason
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        super().__init__(f"{self.path}: {field}={shown}: {reason}")


class UnsafePickleError(DataError):
    """A pickle asked to construct something other than plain data."""


class CheckpointError(DiffplanError):
    """A checkpoint that is missing, truncated or does not match its config."""

"""What a user hands rodfeed in a file: read bounded, refused as bad input (exit 2)."""

from __future__ import annotations

from pathlib import Path

from compensation.errors import InputError
from drivers.files import FileStoreError, read_text


class BadInputError(InputError):
    """Bad command-line input that the core did not see (files, arguments)."""


def read_input(path: Path, max_bytes: int, *, regular_only: bool = False) -> str:
    """A file the user named, as text, of at most `max_bytes` (the limit of its kind:
    `MAX_TEACHING_BYTES`, `MAX_QUERY_BYTES`, `MAX_MODEL_BYTES`); unreadable or larger is
    bad input (exit 2). `regular_only`: a FIFO or a device is refused too (the gateway's
    files: a read that waits for a writer would hold up a reload or a refit)."""
    try:
        return read_text(path, max_bytes=max_bytes, regular_only=regular_only)
    except FileStoreError as exc:
        raise BadInputError(str(exc)) from exc

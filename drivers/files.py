"""Files that must survive a crash: atomic replacement and durable appends.

`write_atomic` writes a temporary file beside the target, fsyncs it, renames it
over the target and fsyncs the directory, so a reader sees the old file or the
new one, never half of either. `append_durable` appends and fsyncs before it
returns, so a line it acknowledged is on disk.

Errors::

    FileStoreError (OSError)   the file or its directory cannot be written
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


class FileStoreError(OSError):
    """A durable write failed; the previous content of the file is intact."""


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path | str, text: str) -> None:
    """Replace `path` with `text` atomically (temporary file, fsync, rename)."""
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    except OSError as exc:
        raise FileStoreError(f"cannot write {target}: {exc.strerror}") from exc
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
        _fsync_directory(directory)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise FileStoreError(f"cannot write {target}: {exc.strerror}") from exc


def append_durable(path: Path | str, text: str, header: str = "") -> None:
    """Append `text`; a new file starts with `header`. On disk when this returns."""
    target = Path(path)
    try:
        new = not target.exists() or target.stat().st_size == 0
        fd = os.open(target, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            data = ((header if new else "") + text).encode("utf-8")
            while data:
                data = data[os.write(fd, data) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        if new:
            _fsync_directory(target.parent if str(target.parent) else Path("."))
    except OSError as exc:
        raise FileStoreError(f"cannot append to {target}: {exc.strerror}") from exc


def read_text(path: Path | str) -> str:
    """The text of a file, with an error that names it."""
    target = Path(path)
    try:
        return target.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise FileStoreError(f"{target}: not UTF-8 text") from exc
    except OSError as exc:
        raise FileStoreError(f"{target}: {exc.strerror or exc}") from exc

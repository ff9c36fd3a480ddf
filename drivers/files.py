"""Files that must survive a crash, and files read within a stated size.

`write_atomic` writes a temporary file beside the target, fsyncs it, renames it
over the target and fsyncs the directory, so a reader sees the old file or the
new one, never half of either. `append_durable` appends and fsyncs before it
returns, so a line it acknowledged is on disk. `read_text` and `read_bytes` read at
most the size their caller states for that kind of file, without reading more
than that into memory first.

Links: a write never goes through a symbolic link. `write_atomic` creates its
temporary file exclusively (O_EXCL, O_NOFOLLOW) and renames it over the target
name, which replaces a link planted there rather than writing to what it points at.
`append_durable` cannot replace (the rows before are the point of an append): a
link, or anything but a regular file, at its path is refused with an error naming
it. Modes: new files get 0666 less the process's umask (the systemd unit's
UMask=0027 gives 0640, readable by the unit's group), as `open` would give them;
the mode of a file replaced is not carried over.

Errors::

    FileStoreError (OSError)   the file or its directory cannot be written, or a file
                               cannot be read (missing, too large, not UTF-8, a link
                               where none may be)
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import stat
from pathlib import Path


class FileStoreError(OSError):
    """A durable write failed (the previous content of the file is intact), or a file
    cannot be read as its caller needs it."""


# Temporary names tried before a write gives up (each is 64 random bits: a clash means
# someone is planting names in the directory).
_TEMPORARY_ATTEMPTS = 16
_READ_CHUNK = 1 << 20


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _directory_of(target: Path) -> Path:
    return target.parent if str(target.parent) else Path(".")


def _create_temporary(directory: Path, name: str) -> tuple[int, Path]:
    """A new file beside the target, ours alone: never an existing name, never a link.
    Mode 0666 less the umask, as the kernel applies it."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    for _ in range(_TEMPORARY_ATTEMPTS):
        tmp = directory / f".{name}.{secrets.token_hex(8)}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(directory))


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def write_atomic(path: Path | str, data: str | bytes, *, durable: bool = True) -> None:
    """Replace `path` with `data` (text is written as UTF-8) atomically: temporary
    file, fsync, rename, fsync of the directory. `durable=False` leaves out the fsyncs
    (a file rewritten every second, where flash wears and the last copy is enough);
    the rename still makes it whole or absent, never half."""
    target = Path(path)
    directory = _directory_of(target)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    try:
        fd, tmp = _create_temporary(directory, target.name)
    except OSError as exc:
        raise FileStoreError(f"cannot write {target}: {exc.strerror or exc}") from exc
    try:
        try:
            _write_all(fd, payload)
            if durable:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
        if durable:
            _fsync_directory(directory)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise FileStoreError(f"cannot write {target}: {exc.strerror or exc}") from exc


def append_durable(path: Path | str, text: str, header: str = "") -> None:
    """Append `text`; a new file starts with `header`. On disk when this returns.

    Only to a regular file at `path` itself: a symbolic link there (or a FIFO, a
    device) is refused and nothing is written."""
    target = Path(path)
    # O_NONBLOCK: a FIFO planted at the path would otherwise block the open.
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    try:
        fd = os.open(target, flags, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise FileStoreError(
                f"cannot append to {target}: it is a symbolic link, and rodfeed does not "
                "write through links; replace it by the file itself"
            ) from exc
        raise FileStoreError(f"cannot append to {target}: {exc.strerror or exc}") from exc
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise FileStoreError(f"cannot append to {target}: not a regular file")
        new = info.st_size == 0
        _write_all(fd, ((header if new else "") + text).encode("utf-8"))
        os.fsync(fd)
        if new:
            _fsync_directory(_directory_of(target))
    except FileStoreError:
        raise
    except OSError as exc:
        raise FileStoreError(f"cannot append to {target}: {exc.strerror or exc}") from exc
    finally:
        os.close(fd)


def _size_text(size: int) -> str:
    for unit, scale in (("MiB", 1 << 20), ("KiB", 1 << 10)):
        if size >= scale and size % scale == 0:
            return f"{size // scale} {unit}"
    return f"{size} bytes"


def read_file(
    path: Path | str, *, max_bytes: int, regular_only: bool = False, follow_links: bool = True
) -> tuple[bytes, os.stat_result]:
    """The content of a file, at most `max_bytes` of it, and the status of what was
    read (its mode, for key files). Larger is refused before it is read (a regular
    file's size) or as soon as the read passes the limit (a pipe, a device).

    `regular_only`: anything but a regular file is refused, and the open does not wait
    for a FIFO's writer (a file of the daemon's own). `follow_links=False`: a symbolic
    link at `path` is refused."""
    target = Path(path)
    flags = os.O_RDONLY | os.O_CLOEXEC
    if regular_only:
        flags |= os.O_NONBLOCK
    if not follow_links:
        flags |= os.O_NOFOLLOW
    try:
        fd = os.open(target, flags)
    except OSError as exc:
        if exc.errno == errno.ELOOP and not follow_links:
            raise FileStoreError(
                f"{target}: a symbolic link, and rodfeed does not read its own files "
                "through links; replace it by the file itself"
            ) from exc
        raise FileStoreError(f"{target}: {exc.strerror or exc}") from exc
    try:
        info = os.fstat(fd)
        regular = stat.S_ISREG(info.st_mode)
        if regular_only and not regular:
            raise FileStoreError(f"{target}: not a regular file")
        limit = _size_text(max_bytes)
        if regular and info.st_size > max_bytes:
            raise FileStoreError(
                f"{target}: {info.st_size} bytes, more than the {limit} such a file may be"
            )
        chunks: list[bytes] = []
        size = 0
        while True:
            chunk = os.read(fd, min(_READ_CHUNK, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
            if size > max_bytes:
                raise FileStoreError(f"{target}: more than the {limit} such a file may be")
        return b"".join(chunks), info
    except FileStoreError:
        raise
    except OSError as exc:
        raise FileStoreError(f"{target}: {exc.strerror or exc}") from exc
    finally:
        os.close(fd)


def read_bytes(
    path: Path | str, *, max_bytes: int, regular_only: bool = False, follow_links: bool = True
) -> bytes:
    """`read_file`'s content."""
    data, _ = read_file(
        path, max_bytes=max_bytes, regular_only=regular_only, follow_links=follow_links
    )
    return data


def read_text(
    path: Path | str, *, max_bytes: int, regular_only: bool = False, follow_links: bool = True
) -> str:
    """The UTF-8 text of a file of at most `max_bytes`, with an error that names it."""
    data = read_bytes(
        path, max_bytes=max_bytes, regular_only=regular_only, follow_links=follow_links
    )
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileStoreError(f"{path}: not UTF-8 text") from exc

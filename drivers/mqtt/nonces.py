"""`NonceFile`: the nonces of accepted signed commands, kept over a restart.

A signed command is accepted once (interfaces §14). The command gate
(`drivers.mqtt.commands.CommandGate`) remembers each accepted nonce until its time is
more than the clock skew old; in memory alone, a restart would forget them, and a
command captured on the broker could be replayed to a gateway restarted within that
skew. `NonceFile` keeps them in a file of the state directory as well:

* each accepted nonce is appended as one line, ``<expiry, POSIX s> <SHA-256 of the
  nonce>``, and fsynced before `remember` returns, so before the command is carried
  out: a command carried out is on disk, a line torn by a power cut is of a command that
  was not;
* at start (`NonceFile.load`) the lines still within their expiry are read back and the
  file is rewritten with them alone (atomically); while running it is rewritten so once
  it holds more than twice the live lines (and at least `COMPACT_AFTER_LINES`), so it
  stays a few kilobytes in use and never beyond `MAX_FILE_BYTES`;
* a file that cannot be read, or that holds a line that is not a nonce line (other than
  a torn last one), has lost the history: the store then says since when it knows
  (`refuse_before_s`, the start plus the skew), and the gate refuses signed commands
  timed before that. The file is replaced by what could be read;
* a line that cannot be written is `NonceStoreError`, and the command is refused: it
  could otherwise be replayed after a restart.

One fsync per accepted signed command, on the event loop: commands are given by people
and scripts, a few a minute, and the fsync before the command runs is the point (a
thread would let an ``abort`` published after the command overtake it). The file is
opened without following a symbolic link.
"""

from __future__ import annotations

import logging
import os
import re
import stat
from pathlib import Path

from drivers.files import FileStoreError, write_atomic
from drivers.mqtt.commands import MAX_CLOCK_SKEW_S, NonceCache, NonceStoreError

NONCE_FILE = "command-nonces"
"""Its name in the state directory."""
COMPACT_AFTER_LINES = 1024
MAX_FILE_BYTES = 16 * 1024 * 1024
"""A file larger than this is not read (its history counts as lost)."""

_LINE = re.compile(r"(\d{1,12}(?:\.\d{1,6})?) ([0-9a-f]{64})")
_log = logging.getLogger(__name__)


class NonceFile(NonceCache):
    """A `NonceCache` whose every entry is also on disk (see the module)."""

    def __init__(self, path: Path, *, refuse_before_s: float | None = None) -> None:
        super().__init__()
        self.path = path
        self.refuse_before_s = refuse_before_s
        self.problem: str | None = None
        """Why the history was lost at load, or None."""
        self._lines = 0

    @classmethod
    def load(
        cls, path: Path, now_s: float, *, max_clock_skew_s: float = MAX_CLOCK_SKEW_S
    ) -> NonceFile:
        """The store of `path` at `now_s` (POSIX seconds); never raises: a file that
        cannot be read or rewritten is said in `problem`."""
        store = cls(path)
        try:
            entries, problem = _read(path)
        except OSError as exc:
            entries, problem = [], f"cannot read {path}: {exc.strerror or exc}"
        for key, expires_s in entries:
            if expires_s >= now_s:
                store._remember_only(key, expires_s)
        if problem is not None:
            store.problem = problem
            store.refuse_before_s = now_s + max_clock_skew_s
        try:
            store.compact()
        except NonceStoreError as exc:
            store.problem = store.problem or str(exc)
        return store

    def _remember_only(self, key: str, expires_s: float) -> None:
        super().remember(key, expires_s)

    def remember(self, key: str, expires_s: float) -> None:
        line = f"{expires_s:.3f} {key}\n".encode("ascii")
        # Opened for each line, not held: a store that is dropped (a test's, a gateway's
        # that is built again) leaves no descriptor behind; the fsync costs far more.
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW
        try:
            fd = os.open(self.path, flags, 0o600)
            try:
                os.write(fd, line)
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            raise NonceStoreError(
                f"cannot record its nonce in {self.path}: {exc.strerror or exc}"
            ) from exc
        self._lines += 1
        super().remember(key, expires_s)
        if self._lines > max(COMPACT_AFTER_LINES, 2 * len(self)):
            try:
                self.compact()
            except NonceStoreError as exc:
                # The line is on disk: the command stands; the next append tries again.
                _log.warning("%s", exc)

    def compact(self, now_s: float | None = None) -> None:
        """Rewrite the file with the live entries alone (atomically)."""
        if now_s is not None:
            self.forget_expired(now_s)
        live = self.live()
        text = "".join(f"{expires_s:.3f} {key}\n" for key, expires_s in live)
        try:
            write_atomic(self.path, text)
        except FileStoreError as exc:
            raise NonceStoreError(f"cannot rewrite {self.path}: {exc.strerror or exc}") from exc
        self._lines = len(live)


def _read(path: Path) -> tuple[list[tuple[str, float]], str | None]:
    """(key, expiry) of the file's lines, and why its history is lost (or None)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NOFOLLOW)
    except FileNotFoundError:
        return [], None
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            return [], f"{path} is not a regular file"
        if info.st_size > MAX_FILE_BYTES:
            return [], f"{path} is larger than {MAX_FILE_BYTES} bytes"
        data = handle.read(MAX_FILE_BYTES + 1)
    lines = data.split(b"\n")
    torn = lines.pop()  # after the last newline: empty, or a line a power cut cut short
    entries: list[tuple[str, float]] = []
    for number, raw in enumerate(lines, start=1):
        found = _LINE.fullmatch(raw.decode("ascii", errors="replace"))
        if found is None:
            return entries, f"{path} line {number} is not a nonce line"
        entries.append((found.group(2), float(found.group(1))))
    del torn
    return entries, None

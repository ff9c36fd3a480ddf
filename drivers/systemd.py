"""systemd's notify protocol (sd_notify): READY, WATCHDOG, STATUS, STOPPING.

A datagram to the unix socket named by $NOTIFY_SOCKET (a leading `@` is the
abstract namespace). Outside systemd the variable is unset and every call is a
no-op, so the service runs the same under a terminal, Docker or the tests.
A few lines instead of a dependency: the protocol is one `sendto`.

One socket for the process's life, opened at the first notification and opened again
only after a send fails: a socket per ping needs a free file descriptor at every ping,
and a process out of them (a flood of connections) missed its pings and was restarted
by systemd, the rig stopped for a flood of nothing. A send waits at most `SEND_TIMEOUT_S`
(systemd reads at once; a reader that does not must not stop the event loop).

Errors: none escape; a failed notification is returned as False (systemd that
misses a watchdog ping restarts the service, which is the right outcome).
"""

from __future__ import annotations

import asyncio
import os
import socket
import time
from collections.abc import Mapping

SEND_TIMEOUT_S = 0.1


class Notifier:
    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self._address = "\0" + address[1:] if address.startswith("@") else address
        self._sock: socket.socket | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        # The watchdog is ours only if systemd set it for this process.
        mine = not pid or pid == str(os.getpid())
        self.watchdog_interval_s: float | None = (
            int(usec) / 1e6 if usec.isdigit() and int(usec) > 0 and mine else None
        )

    @property
    def enabled(self) -> bool:
        return bool(self._address)

    def notify(self, **fields: str | int) -> bool:
        """Send `KEY=value` lines, e.g. notify(READY=1, STATUS="ready")."""
        if not self._address:
            return False
        message = "\n".join(f"{key}={value}" for key, value in fields.items()).encode()
        try:
            self._socket().sendto(message, self._address)
            return True
        except TimeoutError:
            return False  # systemd's queue is full: the next one may pass
        except OSError:
            pass
        # The socket kept may have gone bad (systemd restarted, the socket file replaced):
        # one more try on a fresh one, and the old one kept if none can be had (a process
        # out of file descriptors still has the one it holds).
        try:
            fresh = self._new_socket()
        except OSError:
            return False
        self.close()
        self._sock = fresh
        try:
            fresh.sendto(message, self._address)
        except OSError:
            return False
        return True

    def _socket(self) -> socket.socket:
        if self._sock is None:
            self._sock = self._new_socket()
        return self._sock

    @staticmethod
    def _new_socket() -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.settimeout(SEND_TIMEOUT_S)
        return sock

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def ready(self, status: str) -> bool:
        return self.notify(READY=1, STATUS=status)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def status(self, status: str) -> bool:
        return self.notify(STATUS=status)

    def stopping(self) -> bool:
        return self.notify(STOPPING=1, STATUS="stopping")

    async def keep_watchdog(self, max_lag_s: float) -> None:
        """Ping the watchdog at a third of its interval, but only while the event loop
        keeps its own timers within `max_lag_s`: a loop that cannot, gets no ping, and
        systemd restarts the service. Returns at once when there is no watchdog."""
        interval_s = self.watchdog_interval_s
        if interval_s is None:
            return
        period_s = interval_s / 3.0
        while True:
            before = time.monotonic()
            await asyncio.sleep(period_s)
            if time.monotonic() - before - period_s < max_lag_s:
                self.watchdog()

"""systemd notifications (sd_notify) over ``$NOTIFY_SOCKET``, without libsystemd.

``READY=1`` once the model is warm, ``WATCHDOG=1`` from the main loop at half
the ``$WATCHDOG_USEC`` interval, ``STOPPING=1`` at shutdown. Without
``$NOTIFY_SOCKET`` (not under systemd, or ``Type=simple``) every call is a
no-op. Send errors are swallowed: a notification must never stop the loop.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Mapping

from service.endpoints import unix_socket_address


class SystemdNotifier:
    """Datagram client of systemd's notification socket.

    Parameters
    ----------
    environ
        The environment to read ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` from
        (injected for tests).
    clock
        Monotonic clock, s (injected for tests).
    """

    def __init__(self, environ: Mapping[str, str], clock: Callable[[], float]) -> None:
        addr = environ.get("NOTIFY_SOCKET", "")
        self._address = unix_socket_address(addr)  # "@name": the abstract namespace
        self._clock = clock
        self._sock: socket.socket | None = None
        usec = environ.get("WATCHDOG_USEC", "")
        pid = environ.get("WATCHDOG_PID", "")
        wd_for_us = not pid or pid == str(os.getpid())
        # systemd asks for a ping at least every WATCHDOG_USEC (in µs); half leaves margin
        self.watchdog_interval_s: float | None = None
        if usec.isdigit() and int(usec) > 0 and wd_for_us:
            interval_s = int(usec) / 1e6  # µs -> s
            self.watchdog_interval_s = interval_s / 2
        self._last_ping = -float("inf")

    @property
    def enabled(self) -> bool:
        """Whether a notification socket was given."""
        return bool(self._address)

    def notify(self, message: str) -> bool:
        """Send one notification; False if disabled or the send failed."""
        if not self._address:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(message.encode(), self._address)
        except OSError:
            return False
        return True

    def ready(self) -> bool:
        """``READY=1``: the daemon serves."""
        return self.notify("READY=1")

    def stopping(self) -> bool:
        """``STOPPING=1``: shutdown has begun."""
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        """``STATUS=...``: one line shown by ``systemctl status``."""
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        """``WATCHDOG=1`` if half the watchdog interval has passed since the last ping."""
        if self.watchdog_interval_s is None:
            return False
        now = self._clock()
        if now - self._last_ping < self.watchdog_interval_s:
            return False
        self._last_ping = now
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

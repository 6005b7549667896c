"""The live view of the focus loop: state from the daemon's messages, a rich view, a plot.

:class:`WatchState` takes the ``focus.estimate`` and ``focus.offset``
messages (and optionally the control ``status`` reply) and keeps counters,
rates and the time series; :func:`render` turns it into a rich renderable;
:func:`plot` writes the time series (per-frame estimates, update means and
the accumulated offset) as a PNG on a bare :class:`matplotlib.figure.Figure`
(no pyplot, so no process-wide backend is chosen or changed), and
:func:`save_series` as CSV (where ``watch`` keeps them when the plot fails).
"""

from __future__ import annotations

import collections
import csv
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from rich.console import Group, RenderableType
from rich.panel import Panel
from rich.table import Table

from service.client import background_summary
from service.figures import save_figure_atomic
from service.protocol import EstimateMsg, OffsetMsg

RATE_WINDOW_S = 10.0
SERIES_COLUMNS: Final = ("kind", "t", "estimate_nm", "offset_nm", "state")


@dataclass
class WatchState:
    """What the watcher has seen so far (times are publish times, s since the epoch)."""

    estimates_accepted: int = 0
    estimates_rejected: int = 0
    reasons: collections.Counter[str] = field(default_factory=collections.Counter)
    guards: collections.Counter[str] = field(default_factory=collections.Counter)
    last_estimate: EstimateMsg | None = None
    last_offset: OffsetMsg | None = None
    status: dict[str, Any] | None = None
    status_error: str | None = None
    # time series for the plot
    est_t_s: list[float] = field(default_factory=list)
    est_nm: list[float] = field(default_factory=list)
    upd_t_s: list[float] = field(default_factory=list)
    upd_estimate_nm: list[float] = field(default_factory=list)
    upd_offset_nm: list[float] = field(default_factory=list)
    upd_state: list[str] = field(default_factory=list)
    _recent: collections.deque[tuple[float, bool]] = field(
        default_factory=lambda: collections.deque(maxlen=100_000)
    )
    _recent_updates: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=10_000)
    )

    def update(self, msg: EstimateMsg | OffsetMsg, received_t_s: float) -> None:
        """Account one message received at ``received_t_s`` (s since the epoch)."""
        if isinstance(msg, EstimateMsg):
            self.last_estimate = msg
            self._recent.append((received_t_s, msg.accepted))
            if msg.accepted:
                self.estimates_accepted += 1
            else:
                self.estimates_rejected += 1
                self.reasons[msg.reason or "unknown"] += 1
            if msg.estimate_nm is not None:
                self.est_t_s.append(msg.t)
                self.est_nm.append(msg.estimate_nm)
        else:
            self.last_offset = msg
            self._recent_updates.append(received_t_s)
            self.guards.update(msg.guards)
            self.upd_t_s.append(msg.t)
            self.upd_estimate_nm.append(msg.estimate_nm)
            self.upd_offset_nm.append(msg.offset_nm)
            self.upd_state.append(str(msg.state))

    def rates(self, now_s: float) -> tuple[float, float, float]:
        """Accepted and rejected estimates per second, and updates per second, recently.

        ``now_s`` is the time of the rates, s since the epoch.
        """
        t0 = now_s - RATE_WINDOW_S
        acc = sum(1 for t, ok in self._recent if t >= t0 and ok)
        rej = sum(1 for t, ok in self._recent if t >= t0 and not ok)
        upd = sum(1 for t in self._recent_updates if t >= t0)
        return acc / RATE_WINDOW_S, rej / RATE_WINDOW_S, upd / RATE_WINDOW_S


def _fmt(x: float | None, unit: str = "nm") -> str:
    return "-" if x is None else f"{x:+.1f} {unit}"


def render(state: WatchState, now_s: float | None = None) -> RenderableType:
    """The live view: loop state, last update, rates, guards and rejections.

    ``now_s`` is the time the view shows, s since the epoch (None: the clock's).
    """
    now_s = time.time() if now_s is None else now_s
    acc_hz, rej_hz, upd_hz = state.rates(now_s)
    off = state.last_offset
    loop = Table.grid(padding=(0, 2))
    loop.add_column(style="bold")
    loop.add_column()
    loop_state = off.state if off is not None else (state.status or {}).get("state", "?")
    loop.add_row("state", str(loop_state).upper())
    loop.add_row("offset", _fmt(off.offset_nm if off else None))
    if off is not None:
        loop.add_row("sodium change", f"{off.sodium_km:+.3f} km")
        loop.add_row(
            "last update",
            f"#{off.seq}: estimate {off.estimate_nm:+.1f} +/- {off.estimate_err_nm:.1f} nm, "
            f"delta {off.delta_nm:+.1f} nm, {off.frames_used} used / "
            f"{off.frames_rejected} rejected, {now_s - off.t:.1f} s ago",
        )
        loop.add_row("model", off.model)
    est = state.last_estimate
    if est is not None:
        verdict = "accepted" if est.accepted else f"rejected ({est.reason})"
        loop.add_row(
            "last frame",
            f"seq {est.frame_seq}: {_fmt(est.estimate_nm)} (raw {_fmt(est.raw_estimate_nm)}), "
            f"{verdict}, latency {est.latency_s * 1e3:.1f} ms",
        )
    loop.add_row(
        "rates",
        f"{acc_hz:.1f} accepted/s, {rej_hz:.1f} rejected/s, {upd_hz:.2f} updates/s "
        f"(last {RATE_WINDOW_S:.0f} s)",
    )
    loop.add_row(
        "frames", f"{state.estimates_accepted} accepted, {state.estimates_rejected} rejected"
    )
    if state.status is not None:
        s = state.status
        loop.add_row(
            "daemon",
            f"gain {s.get('gain', '?')}, {s.get('frames_per_update', '?')} frames/update, "
            f"{s.get('frames_received', '?')} received, up {float(s.get('uptime_s', 0)):.0f} s",
        )
        loop.add_row("background", background_summary(s))
    elif state.status_error is not None:
        loop.add_row("daemon", f"[red]{state.status_error}[/red]")
    counts = Table(title="guards and rejections", expand=False)
    counts.add_column("what")
    counts.add_column("count", justify="right")
    for name, n in sorted(state.guards.items()):
        counts.add_row(f"guard {name}", str(n))
    for name, n in sorted(state.reasons.items()):
        counts.add_row(f"rejected: {name}", str(n))
    parts: list[RenderableType] = [Panel(loop, title="focusloop")]
    if state.guards or state.reasons:
        parts.append(counts)
    return Group(*parts)


def plot(state: WatchState, path: Path, *, title: str = "focusloop") -> Path:
    """Write the time series as an image (format from ``path``'s suffix); returns ``path``.

    Drawn on a :class:`matplotlib.figure.Figure` of its own, which renders
    without pyplot: a caller's matplotlib backend is left as it is.
    """
    from matplotlib.figure import Figure

    times = state.est_t_s + state.upd_t_s
    t0 = min(times) if times else 0.0
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    if state.est_t_s:
        ax.plot(
            [t - t0 for t in state.est_t_s],
            state.est_nm,
            ".",
            ms=2,
            alpha=0.4,
            color="tab:gray",
            label="per-frame estimate",
        )
    if state.upd_t_s:
        ut = [t - t0 for t in state.upd_t_s]
        ax.plot(ut, state.upd_estimate_nm, "o-", ms=3, color="tab:blue", label="update estimate")
        ax.step(ut, state.upd_offset_nm, where="post", color="tab:red", label="offset")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("focus (nm RMS)")
    ax.set_title(title)
    if times:
        ax.legend(loc="best", fontsize="small")
    return save_figure_atomic(fig, path, dpi=120)


def series_rows(state: WatchState) -> list[tuple[str, float, float, float | None, str]]:
    """The time series in time order: ``frame`` and ``update`` rows (:data:`SERIES_COLUMNS`)."""
    rows: list[tuple[str, float, float, float | None, str]] = [
        ("frame", t, e, None, "") for t, e in zip(state.est_t_s, state.est_nm, strict=True)
    ]
    rows += [
        ("update", t, e, o, st)
        for t, e, o, st in zip(
            state.upd_t_s, state.upd_estimate_nm, state.upd_offset_nm, state.upd_state, strict=True
        )
    ]
    return sorted(rows, key=lambda r: r[1])


def save_series(state: WatchState, directory: Path | None = None) -> Path:
    """Write the time series to a new CSV file in ``directory`` (default: the temp dir).

    The file gets a fresh unique name (``focusloop-watch-*.csv``), so it never
    replaces anything; returns its path.
    """
    fd, name = tempfile.mkstemp(prefix="focusloop-watch-", suffix=".csv", dir=directory)
    with os.fdopen(fd, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(SERIES_COLUMNS)
        for kind, t, est, off, st in series_rows(state):
            w.writerow([kind, f"{t:.6f}", f"{est:.3f}", "" if off is None else f"{off:.3f}", st])
    return Path(name)

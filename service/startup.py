"""Building a ready-to-run :class:`~service.daemon.Daemon` from its configuration.

Everything that touches the host before the loop serves lives here: the
state path check (first, before the slow model load), the model's load,
verification and warm-up, the background files, the restored state, the
metrics HTTP server and the ZeroMQ context. Each failure is one
:class:`~service.daemon.DaemonStartError` line; ``check-config`` runs the same
checks without serving.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TextIO

import zmq

from service.background import BackgroundError, BackgroundStore, load_background_file, load_mask
from service.config import DaemonConfig, config_warnings
from service.daemon import Clocks, Daemon, DaemonStartError
from service.estimator import Estimator, LoadedModel, ModelLoadError, load_model
from service.logs import Logger, make_logger
from service.metrics import Metrics
from service.notify import SystemdNotifier
from service.state import PersistedState, StateFileError, load_state, set_aside, state_path_problem


def load_checked_model(cfg: DaemonConfig) -> tuple[LoadedModel, Estimator]:
    """Load, verify and warm up the configured model; raises :class:`DaemonStartError`."""
    mc = cfg.model
    try:
        model = load_model(
            mc.path,
            sha256_pin=mc.sha256,
            intra_op_threads=mc.intra_op_threads,
            inter_op_threads=mc.inter_op_threads,
        )
        est = Estimator(model.session, model.meta)
        est.warm_up(max(1, mc.warmup_runs), mc.max_batch)
    except ModelLoadError as exc:
        raise DaemonStartError(str(exc)) from None
    return model, est


def load_background(cfg: DaemonConfig) -> BackgroundStore:
    """The background store from the configured files; raises :class:`DaemonStartError`."""
    bc = cfg.background
    try:
        mask = load_mask(bc.bad_pixel_mask) if bc.bad_pixel_mask is not None else None
        sat = cfg.checks.saturation_adu
        bg = load_background_file(bc.file, mask, saturation_adu=sat) if bc.file else None
    except BackgroundError as exc:
        raise DaemonStartError(str(exc)) from None
    return BackgroundStore(bg, mask, saturation_adu=cfg.checks.saturation_adu)


def check_state_path(path: Path | None) -> None:
    """Refuse a ``state.path`` the daemon could never write; raises :class:`DaemonStartError`.

    Without this check the daemon would serve and log ``state_save_failed`` at
    every update, and a restart would lose the offset.
    """
    if path is None:
        return
    problem = state_path_problem(path)
    if problem is not None:
        raise DaemonStartError(f"state.path: {problem}")


def restore_state(
    path: Path | None, log: Logger, *, wall: Callable[[], float] = time.time
) -> PersistedState | None:
    """The persisted state, or None (no file, or an unusable one: set aside and logged).

    An unusable file is renamed (:func:`service.state.set_aside`, stamped with
    ``wall``) before the first save could replace it, and ``state_file_ignored``
    names the new path. If even the rename fails the daemon refuses to start
    rather than destroy the file.
    """
    if path is None:
        return None
    try:
        st = load_state(path)
    except StateFileError as exc:
        try:
            aside = set_aside(path, dt.datetime.fromtimestamp(wall(), tz=dt.UTC))
        except OSError as err:
            raise DaemonStartError(
                f"state.path: {exc}; cannot set it aside ({err.strerror or err})"
            ) from None
        log.error("state_file_ignored", path=str(path), error=str(exc), moved_to=str(aside))
        return None
    if st is not None:
        log.info("state_restored", offset_nm=st.offset_nm, state=str(st.state))
    return st


def start(
    cfg: DaemonConfig,
    *,
    environ: Mapping[str, str],
    stdout: TextIO,
    clocks: Clocks | None = None,
) -> tuple[Daemon, Callable[[], None]]:
    """Build a ready-to-run daemon; returns it and a cleanup callable.

    Raises
    ------
    DaemonStartError
        A state path, model, background, endpoint or metrics problem (one line).
    """
    from prometheus_client import CollectorRegistry, start_http_server

    clocks = clocks or Clocks()
    log = make_logger(cfg.logging.level, stdout)
    check_state_path(cfg.state.path)  # before the model's load and warm-up, the slow part
    model, _ = load_checked_model(cfg)
    for warning in config_warnings(
        cfg, model_band=model.meta.band, valid_range_nm=model.meta.valid_range_nm
    ):
        log.warning("config_warning", message=warning)
    background = load_background(cfg)
    restored = restore_state(cfg.state.path, log, wall=clocks.wall)
    registry = CollectorRegistry()
    metrics = Metrics(registry)
    server: Any = None
    if cfg.metrics.enabled:
        try:
            server, _thread = start_http_server(
                cfg.metrics.port, addr=cfg.metrics.host, registry=registry
            )
        except OSError as exc:
            raise DaemonStartError(
                f"metrics.port: cannot serve on {cfg.metrics.host}:{cfg.metrics.port} "
                f"({exc.strerror})"
            ) from None
    context = zmq.Context()
    notifier = SystemdNotifier(environ, clocks.mono)

    def cleanup() -> None:
        # The metrics server runs in a daemon thread and dies with the process;
        # server.shutdown() would wait up to its 0.5 s poll interval, for nothing:
        # the stop should be quick (the unit's TimeoutStopSec is 5 s).
        notifier.close()
        context.term()

    try:
        daemon = Daemon(
            cfg,
            model,
            context=context,
            metrics=metrics,
            log=log,
            notifier=notifier,
            background=background,
            restored=restored,
            clocks=clocks,
        )
    except BaseException:
        context.destroy(linger=0)
        if server is not None:
            server.shutdown()
            server.server_close()
        raise
    log.info(
        "started",
        model=model.id,
        model_path=str(model.path),
        band=model.meta.band,
        frames=cfg.endpoints.frames,
        publish=cfg.endpoints.publish,
        control=cfg.endpoints.control,
        metrics=(f"{cfg.metrics.host}:{server.server_port}" if server is not None else "disabled"),
    )
    return daemon, cleanup

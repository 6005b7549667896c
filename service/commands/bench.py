"""``focusloop bench``: frames/s, losses and latency of a daemon, next to raw onnxruntime.

Publishes synthetic frames shaped by the model's metadata (or recorded FITS
frames from ``--data``) at ``--rate`` into a running daemon, or into one it
starts itself with ``--start-daemon``, and prints one JSON document on
stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Any

from service.clitools import UserError, validation_message
from service.protocol import DEFAULT_FRAME_ENDPOINT, DEFAULT_PUB_ENDPOINT


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``bench``."""
    p = subparsers.add_parser(
        "bench",
        help="measure a daemon's throughput and latency",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--rate",
        type=float,
        default=1000.0,
        help="target frames/s (0: closed-loop, max rate; default %(default)g)",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=60.0,
        help="measured run length, s (default %(default)g)",
    )
    p.add_argument(
        "--frames-endpoint",
        default=DEFAULT_FRAME_ENDPOINT,
        help="endpoint to bind the frame PUB on (the daemon connects; default %(default)s)",
    )
    p.add_argument(
        "--results-endpoint",
        default=DEFAULT_PUB_ENDPOINT,
        help="the daemon's estimates PUB endpoint (default %(default)s)",
    )
    p.add_argument("--model", type=Path, help="ONNX model (default: the shipped default model)")
    p.add_argument("--data", type=Path, help="directory of FITS frames to send instead")
    p.add_argument(
        "--start-daemon",
        action="store_true",
        help="start 'focusloop serve' on free loopback ports for the run",
    )
    p.add_argument(
        "--inflight",
        type=int,
        default=256,
        help="closed-loop mode: most frames outstanding (default %(default)d)",
    )
    p.add_argument(
        "--ort-batch",
        type=int,
        default=32,
        help="batch of the raw onnxruntime timing (default %(default)d)",
    )
    p.add_argument(
        "--ort-threads",
        type=int,
        default=1,
        help=(
            "onnxruntime intra-op threads (match the daemon's model.intra_op_threads; "
            "default %(default)d)"
        ),
    )
    p.add_argument(
        "--ort-time-s", type=float, default=2.0, help="seconds per raw timing (default %(default)g)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the synthetic frames (>= 0; default %(default)d)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=10,
        help=(
            "closed-loop mode: lower this process's CPU priority by this much once the "
            "daemon runs, so the load generator yields the cores to the daemon "
            "(0: off; a real camera is another machine; default %(default)d)"
        ),
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=1,
        help=(
            "measured runs, each bracketed by raw onnxruntime timings; the ratio is "
            "the median over rounds (a shared machine's speed drifts; default %(default)d)"
        ),
    )
    p.set_defaults(func=_run)


def _say(msg: str) -> None:
    print(f"bench: {msg}", file=sys.stderr, flush=True)


def _run(args: argparse.Namespace) -> int:
    import numpy as np
    from pydantic import ValidationError

    from service import bench_load as load
    from service import bench_stats as stats
    from service import benchmark as bm
    from service.estimator import ModelLoadError, load_model
    from service.model_meta import default_model_path
    from service.window import preprocess_batch

    if args.seed < 0:  # numpy's generators take only non-negative seeds
        raise UserError(f"--seed: must be >= 0, got {args.seed}")
    model_path: Path = args.model if args.model is not None else default_model_path()
    if not model_path.is_file():
        raise UserError(f"--model {model_path}: no such file")
    if args.data is not None and not args.data.is_dir():
        raise UserError(f"--data {args.data}: not a directory")
    try:
        cfg = bm.BenchConfig(
            rate_hz=args.rate,
            duration_s=args.duration_s,
            frames_endpoint=args.frames_endpoint,
            results_endpoint=args.results_endpoint,
            inflight=args.inflight,
            ort_batch=args.ort_batch,
            ort_threads=args.ort_threads,
            ort_time_s=args.ort_time_s,
            seed=args.seed,
        )
    except ValidationError as exc:
        raise UserError(validation_message(exc, {"rate_hz": "--rate"})) from None
    try:
        # the daemon's checks and session options; the raw timing runs this session
        model = load_model(
            model_path,
            sha256_pin=None,
            intra_op_threads=cfg.ort_threads,
            inter_op_threads=1,
            key="--model",
        )
    except ModelLoadError as exc:
        raise UserError(str(exc)) from None
    meta = model.meta

    rng = np.random.default_rng(cfg.seed)
    try:
        templates = (
            load.fits_templates(args.data)
            if args.data is not None
            else load.synthetic_templates(meta, rng)
        )
    except bm.BenchError as exc:
        raise UserError(str(exc)) from None

    if args.rounds < 1:
        raise UserError(f"--rounds: must be >= 1, got {args.rounds}")
    if not 0 <= args.nice <= 19:
        raise UserError(f"--nice: must be 0 to 19, got {args.nice}")
    windows = preprocess_batch(
        np.stack([t.pixels for t in templates[:64]]), window_px=meta.window_px
    )

    def time_raw() -> dict[str, Any]:
        _say("timing raw onnxruntime")
        return bm.raw_onnxruntime(
            model,
            windows,
            batch=cfg.ort_batch,
            threads=cfg.ort_threads,
            time_s=cfg.ort_time_s,
        )

    load_before = os.getloadavg()[0]
    # The machine's speed drifts (it is shared): each measured run is
    # bracketed by two raw timings and compared with their mean.
    raws = [time_raw()]
    results: list[dict[str, Any]] = []
    lifetime = bm.DaemonLifetime()
    try:
        with contextlib.ExitStack() as stack:
            run_cfg = cfg
            if args.start_daemon:
                _say(f"starting a daemon with {model_path}")
                ep = stack.enter_context(bm.started_daemon(model_path, lifetime=lifetime))
                run_cfg = cfg.model_copy(
                    update={"frames_endpoint": ep.frames, "results_endpoint": ep.publish}
                )
            if cfg.rate_hz == 0 and args.nice > 0:
                # after the daemon was started, so that it keeps its priority;
                # the raw timings run with nothing else busy, where it does not matter
                bm.lower_priority(args.nice)
                _say(f"closed loop: bench at nice +{args.nice}")
            for r in range(args.rounds):
                if args.rounds > 1:
                    _say(f"round {r + 1} of {args.rounds}")
                results.append(bm.run_bench(run_cfg, templates, progress=_say))
                raws.append(time_raw())
    except bm.BenchError as exc:
        raise UserError(str(exc)) from None
    rounds = stats.round_summaries(results, raws)
    pick = stats.median_round(rounds)
    result, raw = results[pick], raws[pick + 1]
    est = result["estimated_fps"]
    report: dict[str, Any] = {
        "target_rate_hz": cfg.rate_hz,
        "duration_s": cfg.duration_s,
        "mode": "paced" if cfg.rate_hz > 0 else f"closed-loop (inflight {cfg.inflight})",
        "bench_nice": args.nice if cfg.rate_hz == 0 else 0,
        "source": f"data:{args.data}" if args.data is not None else "synthetic",
        "started_daemon": bool(args.start_daemon),
        # a started daemon's start-up and SIGTERM-to-exit times, after the runs
        "daemon_lifetime": lifetime.as_json() if args.start_daemon else None,
        **result,
        "onnxruntime": raw,
        "throughput_ratio": rounds[pick]["throughput_ratio"] if est else None,
        "rounds": rounds,
        "model": {
            "path": str(model_path),
            "id": model.id,
            "band": meta.band,
            "pixscale_arcsec": meta.pixscale_arcsec,
            "input_shape": list(meta.input_shape),
        },
        # the machine may be shared: the load says how much of it the run had
        "host": {
            "cpus": os.cpu_count(),
            "loadavg_1m_before": load_before,
            "loadavg_1m_after": os.getloadavg()[0],
        },
    }
    print(json.dumps(report, indent=2))
    if args.start_daemon and lifetime.exit_code != 0:
        print(
            f"focusloop: warning: the started daemon exited with {lifetime.exit_code}, "
            "not 0, at SIGTERM",
            file=sys.stderr,
        )
    return 0

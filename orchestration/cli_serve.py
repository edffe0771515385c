"""``classroom serve``: run the teacher service until SIGTERM/SIGINT.

On SIGTERM the health status turns NOT_SERVING, new calls are refused, running calls get
``--grace`` seconds to finish, everything acknowledged is already committed, the store is
closed and the process exits 0. When the store stops committing (a full disk, a lost
volume, another process holding the database's write lock), the server logs the cause,
turns NOT_SERVING, and exits with code 75 (``STORE_FAILED_EXIT``) so that a supervisor
restarts it: a restart reloads exactly what was committed.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from typing import Any

__all__ = ["STORE_FAILED_EXIT", "register"]

STORE_FAILED_EXIT = 75
"""Exit code of ``classroom serve`` when its store stopped committing (EX_TEMPFAIL: a
supervisor should restart it)."""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the teacher service (gRPC) that keeps one teacher per student",
        description=(
            "Serve classroom.v1.TeacherService. State lives in one SQLite file (WAL): every "
            "acknowledged report is committed first, so after a crash or kill -9 a restart "
            "continues every student exactly where it stopped."
        ),
    )
    parser.add_argument(
        "--db",
        default="classroom.db",
        help="SQLite file of the service (default: classroom.db; ':memory:' for throwaway)",
    )
    parser.add_argument(
        "--address",
        default="127.0.0.1:50051",
        help="host:port to listen on (default: loopback only; port 0 picks a free port)",
    )
    parser.add_argument(
        "--sync",
        choices=("normal", "full"),
        default="normal",
        help="'normal' survives kill -9 of the server; 'full' also survives power loss "
        "(an fsync per group commit)",
    )
    parser.add_argument("--token-file", help="require 'authorization: Bearer <token in file>'")
    parser.add_argument("--tls-cert", help="PEM certificate chain: serve TLS")
    parser.add_argument("--tls-key", help="PEM private key of --tls-cert")
    parser.add_argument(
        "--max-workers",
        type=int,
        default=512,
        help="streams (RunEpisodes, WatchCurriculum) open at once; one more is refused with "
        "RESOURCE_EXHAUSTED. Health and unary calls are not counted (default 512)",
    )
    parser.add_argument(
        "--open-timeout",
        type=float,
        default=10.0,
        help="seconds a RunEpisodes stream may take to send its 'open' before the server "
        "ends it with DEADLINE_EXCEEDED (default 10)",
    )
    parser.add_argument(
        "--refit-workers",
        type=int,
        default=1,
        help="processes that run ALP-GMM refits off the server's GIL (0: refit in-process)",
    )
    parser.add_argument(
        "--grace", type=float, default=5.0, help="seconds running calls get on shutdown"
    )
    parser.add_argument(
        "--http",
        metavar="HOST:PORT",
        help="also serve the read-only live dashboard there (a bare PORT: loopback only; "
        "behind --token-file and --tls-cert as the gRPC service is)",
    )
    parser.add_argument(
        "--tensorboard",
        metavar="DIR",
        help="write each student's curriculum (scalars and the task density) to "
        "TensorBoard event files under DIR/<classroom>/<student> at every refit",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from teacher_service.threads import limit_threads

    limit_threads(1, include_torch=False)
    # Python's default GIL switch interval (5 ms): with refits in worker processes, the
    # 1 ms that the thread-per-stream server used made no measurable difference.

    from teacher_service.auth import read_tls_pair, read_token_file
    from teacher_service.server import create_server

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError("--tls-cert and --tls-key go together")
    token = read_token_file(args.token_file) if args.token_file else None
    tls_cert = tls_key = None
    if args.tls_cert:
        tls_cert, tls_key = read_tls_pair(args.tls_cert, args.tls_key)
    server, port = create_server(
        args.address,
        db=args.db,
        sync=args.sync,
        token=token,
        tls_cert=tls_cert,
        tls_key=tls_key,
        max_workers=args.max_workers,
        open_timeout_s=args.open_timeout,
        refit_workers=args.refit_workers,
        http=args.http,
        tensorboard=args.tensorboard,
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    server.start()
    host = args.address.rsplit(":", 1)[0]
    scheme = "tls" if tls_cert else "plaintext"
    print(f"serving on {host}:{port} ({scheme}, db={args.db})", flush=True)
    if server.dashboard is not None:
        print(f"dashboard on {server.dashboard.url}", flush=True)
    while not stop.wait(0.5):
        failure = server.store_failure
        if failure is not None:
            # Memory is ahead of the file now: exit (after draining) so that a supervisor
            # restarts the service, which reloads exactly what was committed.
            print(
                f"the store cannot commit ({failure}): stopping with exit code "
                f"{STORE_FAILED_EXIT}; restart the service once the store can commit again",
                file=sys.stderr,
                flush=True,
            )
            server.stop(args.grace)
            return STORE_FAILED_EXIT
    print("shutting down: draining calls and closing the store", flush=True)
    server.stop(args.grace)
    print("stopped", flush=True)
    return 0

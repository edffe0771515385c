"""Server CPU per ALP-GMM report: this checkout against another, and the asyncio echo.

    .venv/bin/python benchmarks/service_load/ab_cpu.py OTHER_ROOT [--rounds 3] [--rate R]
        [--batch N]

OTHER_ROOT is a checkout of the code to compare with (e.g. ``git worktree add
/tmp/base <commit>``); its server runs with this checkout's interpreter and
``PYTHONPATH=OTHER_ROOT``. Each round runs, one after the other, the saturated asyncio
load of ``benchmarks/teacher_service_load.py`` (64 ALP-GMM students, 300 timed episodes
each, refit worker 1) against this checkout's ``classroom serve``, the other one's,
grpc's asyncio echo server, and this checkout's server with ``random`` teachers (the
service's own machinery, without ALP-GMM's refits and nearest-neighbour searches), and
prints each one's figures. The order rotates from
round to round, so that a change of the machine's load falls on every server alike.

Server CPU (user + system, the server and its refit worker processes, from /proc) per
report is the figure: unlike wall time, it does not grow when other processes take the
cores. It is printed per round and as the median of the rounds, with the ratios
this / other and this / echo. ``refit_share`` is the part of it spent fitting GMMs in
the refit worker: work the echo server has no counterpart for. ``threads`` splits the
server process's own CPU per report by thread (the event loop, the store's writer, grpc's
threads), from the OS thread names the service sets. ``--batch N`` adds a ``batched`` row:
this checkout's server with each student reporting N results per RunEpisodes message
(EpisodeResults, as the copies of a vector environment), against the echo's one per
message.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from benchmarks import teacher_service_load as bench  # noqa: E402
from student_worker.hardware import describe  # noqa: E402
from teacher_service.threads import limit_threads  # noqa: E402

SHAPE = (64, 2, 50, 300, 250)
"""students, client processes, warm-up episodes, timed episodes, stagger (fit_rate)."""


def own_cpu_s(pid: int) -> float:
    """CPU seconds of process ``pid`` alone (its threads, not its children)."""
    return bench.stat_cpu_s(Path(f"/proc/{pid}/stat"))


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of each named thread group of process ``pid``: its threads by their OS
    name (``teacher-loop``, ``store-writer``, grpc's own; a pool's numbered threads
    summed), so that one can see where a report's CPU goes."""
    groups: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip().rstrip("0123456789_")
            cpu = bench.stat_cpu_s(task / "stat")
        except FileNotFoundError:  # the thread ended meanwhile
            continue
        groups[name] = groups.get(name, 0.0) + cpu
    return groups


def run_teacher(
    root: Path, algorithm: str = "alp-gmm", rate: float = 0.0, batch: int = 1
) -> dict[str, Any]:
    """The load against one checkout's server, and where its CPU went in the timed part:
    ``refit_share`` is the part spent in its refit worker process (GMM fits), ``threads``
    the server process's own CPU per report by thread (see :func:`thread_cpu_s`; threads
    that ended during the run are missing, the kernel forgets them)."""
    db = Path(tempfile.mkdtemp()) / "load.db"
    server, address = bench.start_server(bench.serve_command(db, "--refit-workers", "1"), root)

    def counters() -> dict[str, float]:
        tree = {"(tree)": bench.process_tree_cpu_s(server.pid), "(own)": own_cpu_s(server.pid)}
        return {**tree, **thread_cpu_s(server.pid)}

    try:
        bench.setup_classroom(address, SHAPE[0], algorithm)
        result = bench.run_load(
            "aio", address, server.pid, *SHAPE, rate, counters=counters, batch=batch
        )
        spent = result.pop("counted_s")
        tree, own = spent.pop("(tree)"), spent.pop("(own)")
        threads = {
            name: round(1e6 * cpu / result["reports"], 1)
            for name, cpu in sorted(spent.items(), key=lambda item: -item[1])
            if cpu > 0
        }
        return {**result, "refit_share": (tree - own) / tree, "threads": threads}
    finally:
        bench.stop_server(server)


def run_echo(rate: float = 0.0) -> dict[str, float]:
    echo, address = bench.start_echo("aio")
    try:
        return bench.run_load("aio", address, echo.pid, *SHAPE, rate)
    finally:
        echo.terminate()
        echo.wait(30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("other", type=Path, help="the checkout to compare with")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--rate",
        type=float,
        default=0.0,
        help="reports per second in all, paced (an offered load: compare p99); 0 saturates",
    )
    parser.add_argument(
        "--batch",
        type=int,
        default=0,
        help="also run this checkout with N results per RunEpisodes message (EpisodeResults: "
        "each student holds N tasks, as a vector environment's copies): the 'batched' row",
    )
    args = parser.parse_args()
    limit_threads(1, include_torch=False)
    print(describe())
    print(f"this: {ROOT}  other: {args.other.resolve()}  load shape: {SHAPE}  rate: {args.rate}")
    rate = args.rate
    runs = {
        "this": lambda: run_teacher(ROOT, rate=rate),
        "other": lambda: run_teacher(args.other, rate=rate),
    }
    runs["echo"] = lambda: run_echo(rate)
    # The service's own machinery (streams, registry, store) under a teacher that does
    # almost nothing: what ALP-GMM's work (refits, nearest neighbours) adds shows beside it.
    runs["random"] = lambda: run_teacher(ROOT, "random", rate)
    if args.batch > 1:
        runs["batched"] = lambda: run_teacher(ROOT, rate=rate, batch=args.batch)
    order = list(runs)
    cpu: dict[str, list[float]] = {name: [] for name in runs}
    p99: dict[str, list[float]] = {name: [] for name in runs}
    for round_ in range(args.rounds):
        turn = round_ % len(order)
        for name in order[turn:] + order[:turn]:
            result = runs[name]()
            cpu[name].append(result["server_us"])
            p99[name].append(result["p99_ms"])
            shown = {k: v if isinstance(v, dict) else round(v, 2) for k, v in result.items()}
            print(f"round {round_ + 1} {name:5} {shown}  load {os.getloadavg()[0]:.1f}", flush=True)
    median = {name: statistics.median(values) for name, values in cpu.items()}
    print("median server us/report:", {k: round(v, 1) for k, v in median.items()})
    print("median p99 ms:", {k: round(statistics.median(v), 1) for k, v in p99.items()})
    print(
        f"this / other {median['this'] / median['other']:.2f}, "
        f"this / echo {median['this'] / median['echo']:.2f}, "
        f"other / echo {median['other'] / median['echo']:.2f}, "
        f"random (this checkout, random teacher) / echo {median['random'] / median['echo']:.2f}"
    )
    if "batched" in median:
        print(
            f"batched ({args.batch} results per message, this checkout) / echo (one per "
            f"message) {median['batched'] / median['echo']:.2f}"
        )


if __name__ == "__main__":
    main()

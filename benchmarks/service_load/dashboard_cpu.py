"""Server CPU per ALP-GMM report with the live dashboard off, on with no page, and on
with ten open pages.

    .venv/bin/python benchmarks/service_load/dashboard_cpu.py [--rounds 3] [--rate R]

Each round runs the saturated asyncio load of ``benchmarks/teacher_service_load.py`` (the
shape of ``ab_cpu.py``: 64 ALP-GMM students, 300 timed episodes each, one refit worker)
against three ``classroom serve`` processes of this checkout, in an order that rotates
from round to round:

- ``off``: no ``--http``;
- ``idle``: ``--http``, no page open;
- ``pages``: ``--http`` with ten pages open for the whole load, as a browser holds them:
  the classrooms page and nine student pages (nine different students, so nine feeds),
  each an event stream read by a separate process (its CPU is not the server's).

The figure is the server's CPU (user + system, the server and its refit worker, from
/proc) per report, and its ratio to ``off``. The page readers also count the updates
they received, to show the pages were live.

On a shared machine those ratios move by several percent from run to run, more than
the dashboard costs, so ``--direct`` also measures that cost itself, in one process with
nothing else in it: the CPU time (``time.process_time``) of one student page's update
(the view, the figures, their JSON) for ALP-GMM students of 2,000 episodes, and of one
refresh of the classrooms page with 64 students; ten pages cost nine updates and half a
classrooms refresh a second (the pages' pace).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from benchmarks import teacher_service_load as bench  # noqa: E402
from benchmarks.service_load.ab_cpu import SHAPE  # noqa: E402
from student_worker.hardware import describe  # noqa: E402
from teacher_service.threads import limit_threads  # noqa: E402

PAGES = ["stream/classrooms"] + [
    f"stream/students/{bench.CLASSROOM}/s{i:03d}" for i in range(0, 63, 7)
]
"""Ten pages: the classrooms page and nine students'."""


def read_page(url: str, stop: Any, out: Any) -> None:
    """Read one page's event stream until ``stop``; put the number of updates."""
    updates = 0
    with urllib.request.urlopen(url, timeout=60) as response:
        out.put(("open", url))
        while not stop.is_set():
            line = response.readline()
            if not line:
                break
            updates += line.startswith(b"event: update")
    out.put(("updates", updates))


def run(mode: str, rate: float) -> dict[str, Any]:
    db = Path(tempfile.mkdtemp()) / "load.db"
    extra = ["--refit-workers", "1"] + (["--http", "127.0.0.1:0"] if mode != "off" else [])
    server, address = bench.start_server(bench.serve_command(db, *extra))
    readers: list[Any] = []
    ctx = mp.get_context("spawn")
    stop, out = ctx.Event(), ctx.Queue()
    try:
        url = ""
        if mode != "off":
            assert server.stdout is not None
            url = server.stdout.readline().split()[2]
        bench.setup_classroom(address, SHAPE[0], "alp-gmm")
        if mode == "pages":
            readers = [ctx.Process(target=read_page, args=(url + p, stop, out)) for p in PAGES]
            for reader in readers:
                reader.start()
            for _ in readers:
                assert out.get(timeout=60)[0] == "open"
            time.sleep(1.0)
        result = bench.run_load("aio", address, server.pid, *SHAPE, rate)
        if readers:
            stop.set()
            time.sleep(PAGES_GRACE_S)
        return result
    finally:
        bench.stop_server(server)
        updates = 0
        for reader in readers:
            reader.join(30)
        while readers and not out.empty():
            kind, value = out.get()
            updates += value if kind == "updates" else 0
        if readers:
            print(f"  the ten pages received {updates} updates", flush=True)


PAGES_GRACE_S = 0.5


def direct() -> None:
    """The CPU time of one student-page update and one classrooms refresh, in-process."""
    from benchmarks.teacher_service_load import reward_of
    from teacher_service.client import TeacherClient
    from teacher_service.dashboard import pages
    from teacher_service.server import create_server

    server, port = create_server("127.0.0.1:0", http="127.0.0.1:0")
    server.start()
    try:
        with TeacherClient(f"127.0.0.1:{port}", timeout=60) as client:
            client.create_classroom(bench.CLASSROOM, bench.LOW, bench.HIGH, ("height", "spacing"))
            for i in range(SHAPE[0]):
                client.add_student(bench.CLASSROOM, f"s{i:03d}", "alp-gmm", seed=i)
            for i in range(0, 63, 7):
                with client.episodes(bench.CLASSROOM, f"s{i:03d}") as stream:
                    task = stream.first()
                    for _ in range(2000):
                        task = stream.report(task.task_id, reward_of(task.values))
        hub = server.dashboard.hub

        async def measure() -> tuple[float, float]:
            subscribers = [
                await hub.join_student(bench.CLASSROOM, f"s{i:03d}", (0, 1))
                for i in range(0, 63, 7)
            ]
            feeds = list(hub.feeds.values())
            start = time.process_time()
            for _ in range(20):
                for feed in feeds:
                    await feed._refresh(curriculum=False)
            update = (time.process_time() - start) / (20 * len(feeds))
            start = time.process_time()
            for _ in range(20):
                pages.classrooms_table(await hub.classrooms(), hub.activity)
            classrooms = (time.process_time() - start) / 20
            for i, subscriber in zip(range(0, 63, 7), subscribers, strict=True):
                hub.leave_student((bench.CLASSROOM, f"s{i:03d}"), subscriber)
            return update, classrooms

        update, classrooms = server._loop.call(measure())
    finally:
        server.stop()
    per_second = 9 * update + classrooms / 2
    print(
        f"direct: {1e3 * update:.2f} ms per student-page update, {1e3 * classrooms:.2f} ms per "
        f"classrooms refresh (64 students): ten pages cost {1e3 * per_second:.1f} ms of CPU "
        "per second"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--direct", action="store_true", help="only the in-process measurement")
    parser.add_argument("--rate", type=float, default=0.0, help="reports/s in all; 0 saturates")
    args = parser.parse_args()
    limit_threads(1, include_torch=False)
    print(describe())
    if args.direct:
        direct()
        return
    print(f"load shape: {SHAPE}  rate: {args.rate}  pages: {len(PAGES)}")
    modes = ["off", "idle", "pages"]
    cpu: dict[str, list[float]] = {m: [] for m in modes}
    for round_ in range(args.rounds):
        turn = round_ % len(modes)
        for mode in modes[turn:] + modes[:turn]:
            result = run(mode, args.rate)
            cpu[mode].append(result["server_us"])
            shown = {k: round(v, 2) for k, v in result.items() if not isinstance(v, dict)}
            print(f"round {round_ + 1} {mode:5} {shown}  load {os.getloadavg()[0]:.1f}", flush=True)
    median = {m: statistics.median(v) for m, v in cpu.items()}
    print("median server us/report:", {k: round(v, 1) for k, v in median.items()})
    print(
        f"idle / off {median['idle'] / median['off']:.3f}, "
        f"pages / off {median['pages'] / median['off']:.3f}"
    )


if __name__ == "__main__":
    main()

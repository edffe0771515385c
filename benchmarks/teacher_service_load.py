"""Load benchmark of the teacher service, beside a plain grpcio echo server.

    .venv/bin/python benchmarks/teacher_service_load.py            # the full run
    .venv/bin/python benchmarks/teacher_service_load.py --quick    # a smoke run

1. Throughput and latency: ``--students`` concurrent students (64), each a thread with its
   own RunEpisodes stream, spread over ``--client-processes`` processes, run ALP-GMM
   against ``classroom serve`` (a separate process, file database, group commit); the
   teacher's refits (every 250 episodes) fall inside the measured window. The same load
   runs against an echo server with the same message shapes on the same method, in the
   same run; the ratio of the two throughputs is the figure to compare.
2. Restart: a database of ``--restart-students`` x ``--restart-episodes`` ALP-GMM episodes,
   built in-process through the registry (``--restart-distinct`` real students, copied row
   by row to the others: same work to reload), then timed: reloading the registry, and a
   ``classroom serve`` process from start to its first answered call.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from teacher_service.threads import limit_threads  # noqa: E402

CLASSROOM = "bench"
LOW, HIGH = [0.0, 0.0], [3.0, 6.0]


def reward_of(task: np.ndarray) -> float:
    """A smooth toy return in [-150, 350]: best near (1, 3)."""
    return float(-150 + 500 * np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


# -- servers (subprocesses) ------------------------------------------------------------


def _echo_handler(run: Any) -> Any:
    import grpc

    from teacher_service.api import teacher_pb2 as pb

    return grpc.method_handlers_generic_handler(
        "classroom.v1.TeacherService",
        {
            "RunEpisodes": grpc.stream_stream_rpc_method_handler(
                run,
                request_deserializer=pb.RunEpisodesRequest.FromString,
                response_serializer=pb.RunEpisodesResponse.SerializeToString,
            )
        },
    )


def echo_main(flavour: str, port_file: str) -> None:
    """A plain grpcio server answering RunEpisodes with a fixed task: the reference.

    ``sync`` is grpc's thread-per-stream server, ``aio`` its asyncio server (the one the
    teacher service runs on); the faster of the two is the reference for the ratio.
    """
    limit_threads(1, include_torch=False)
    import grpc

    from teacher_service.api import teacher_pb2 as pb

    def answer(request: Any, episodes: int) -> Any:
        return pb.RunEpisodesResponse(
            task=pb.Task(task_id=f"t1.{episodes}", values=[1.5, 3.0]), episodes=episodes
        )

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if flavour == "sync":

        def run(requests: Iterator[Any], context: Any) -> Iterator[Any]:
            episodes = 0
            for request in requests:
                episodes += request.WhichOneof("kind") == "result"
                yield answer(request, episodes)

        server = grpc.server(futures.ThreadPoolExecutor(max_workers=512))
        server.add_generic_rpc_handlers((_echo_handler(run),))
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        Path(port_file).write_text(str(port))
        stop.wait()
        server.stop(1).wait()
        return

    async def run_aio(requests: Any, context: Any) -> Any:
        episodes = 0
        async for request in requests:
            episodes += request.WhichOneof("kind") == "result"
            yield answer(request, episodes)

    async def serve() -> None:
        server = grpc.aio.server()
        server.add_generic_rpc_handlers((_echo_handler(run_aio),))
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        Path(port_file).write_text(str(port))
        while not stop.is_set():
            await asyncio.sleep(0.1)
        await server.stop(1)

    asyncio.run(serve())


def serve_command(db: Path, *extra: str) -> list[str]:
    cli = [sys.executable, "-m", "orchestration.cli", "serve"]
    return [*cli, "--db", str(db), "--address", "127.0.0.1:0", *extra]


def start_server(args: list[str], root: Path = ROOT) -> tuple[subprocess.Popen[str], str]:
    """Start ``args`` (a ``classroom serve``) in the checkout ``root``, with its code first
    on the path; its address once it serves."""
    env = None if root == ROOT else {**os.environ, "PYTHONPATH": str(root)}
    process = subprocess.Popen(
        args, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    assert process.stdout is not None
    line = process.stdout.readline()
    if not line.startswith("serving on "):
        process.kill()
        raise RuntimeError(f"the server of {root} did not start: {line!r}")
    return process, line.split()[2]


def stop_server(process: subprocess.Popen[str]) -> None:
    process.send_signal(signal.SIGTERM)
    process.communicate(timeout=60)


def start_echo(flavour: str) -> tuple[subprocess.Popen[str], str]:
    with tempfile.TemporaryDirectory() as folder:
        port_file = Path(folder) / "port"
        process = subprocess.Popen(
            [sys.executable, __file__, "--echo-server", flavour, str(port_file)],
            cwd=ROOT,
            text=True,
        )
        deadline = time.monotonic() + 60
        while not port_file.exists() or not port_file.read_text():
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError("echo server did not start")
            time.sleep(0.05)
        return process, f"127.0.0.1:{port_file.read_text()}"


# -- load (client processes, one thread per student) -----------------------------------


def stat_cpu_s(stat: Path) -> float:
    """CPU seconds (user + system) in a ``/proc/PID/stat`` or ``/proc/PID/task/TID/stat``."""
    fields = stat.read_text().rsplit(")", 1)[1].split()  # the name may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def process_tree_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) used so far by process ``pid`` and its live children."""
    total = 0.0
    pending = [pid]
    while pending:
        current = pending.pop()
        try:
            total += stat_cpu_s(Path(f"/proc/{current}/stat"))
            for task in Path(f"/proc/{current}/task").iterdir():
                pending.extend(int(c) for c in (task / "children").read_text().split())
        except (FileNotFoundError, ProcessLookupError):
            continue  # it exited meanwhile
    return total


def client_main(
    kind: str,
    address: str,
    students: list[str],
    warmups: list[int],
    episodes: int,
    interval_s: float,
    start: Any,
    out: Any,
    batch: int = 1,
) -> None:
    """One client process running ``students``, each with its own RunEpisodes stream.

    ``kind`` ``sync``: a thread per student using :class:`TeacherClient`'s episode stream,
    as a Ray worker does; ``aio``: one asyncio loop driving every stream with grpc's
    asyncio client, a cheaper load generator (its CPU is shared with the server here).
    With ``interval_s`` > 0 each student reports on a fixed schedule (one report every
    ``interval_s``, as a student that spends that long on each episode), so latency is
    measured at a known offered load instead of at saturation.
    """
    limit_threads(1, include_torch=False)
    run = _sync_students if kind == "sync" else _aio_students
    share = Share(address, students, warmups, episodes, interval_s, batch)
    results, cpu_s = run(share, start, out)
    out.put(("done", (results, cpu_s)))


@dataclass(frozen=True)
class Share:
    """One client process's part of the load."""

    address: str
    students: list[str]
    warmups: list[int]
    episodes: int
    interval_s: float
    """Seconds between a student's reports (0: back to back)."""
    batch: int = 1
    """Results per RunEpisodes message (``aio`` only): each student holds that many tasks
    (a vector environment's copies) and reports them together (EpisodeResults)."""

    def first_due(self, index: int, now: float) -> float:
        """When student ``index`` reports first: the schedules spread over one interval."""
        return now + self.interval_s * index / len(self.students)

    def pace(self, due: float, now: float) -> tuple[float, float]:
        """Seconds to wait before the report due at ``due``, and when the next one is due."""
        if self.interval_s <= 0:
            return 0.0, due
        return max(0.0, due - now), due + self.interval_s


def _sync_students(share: Share, start: Any, out: Any) -> tuple[list[tuple[float, bool]], float]:
    from teacher_service.client import TeacherClient

    results: list[tuple[float, bool]] = []
    lock = threading.Lock()
    ready = threading.Barrier(len(share.students) + 1)

    def student_loop(index: int, student: str, warmup: int) -> None:
        client = TeacherClient(share.address, timeout=30)
        own: list[tuple[float, bool]] = []
        with client.episodes(CLASSROOM, student) as stream:
            task = stream.first()
            for _ in range(warmup):
                task = stream.report(task.task_id, reward_of(task.values))
            ready.wait()
            start.wait()
            due = share.first_due(index, time.perf_counter())
            for _ in range(share.episodes):
                wait_s, due = share.pace(due, time.perf_counter())
                time.sleep(wait_s)
                t0 = time.perf_counter()
                task = stream.report(task.task_id, reward_of(task.values))
                assert stream.last is not None
                own.append((time.perf_counter() - t0, stream.last.curriculum_changed))
        client.close()
        with lock:
            results.extend(own)

    threads = [
        threading.Thread(target=student_loop, args=(i, s, w))
        for i, (s, w) in enumerate(zip(share.students, share.warmups, strict=True))
    ]
    for thread in threads:
        thread.start()
    ready.wait()
    out.put(("ready", None))
    start.wait()
    cpu0 = time.process_time()
    for thread in threads:
        thread.join()
    return results, time.process_time() - cpu0


def _aio_students(share: Share, start: Any, out: Any) -> tuple[list[tuple[float, bool]], float]:
    import grpc

    from teacher_service.api import teacher_pb2 as pb
    from teacher_service.api import teacher_pb2_grpc as pb_grpc

    results: list[tuple[float, bool]] = []

    async def main() -> float:
        channel = grpc.aio.insecure_channel(share.address)
        stub = pb_grpc.TeacherServiceStub(channel)
        warmed = 0
        all_warm, go = asyncio.Event(), asyncio.Event()

        async def student_loop(index: int, student: str, warmup: int) -> None:
            nonlocal warmed
            call = stub.RunEpisodes()
            opening = pb.RunEpisodesRequest.Open(
                classroom_id=CLASSROOM, student_id=student, first_task=True
            )
            await call.write(pb.RunEpisodesRequest(open=opening))
            held = [(await call.read()).task]
            for _ in range(share.batch - 1):  # the other copies' tasks
                request = pb.SampleTaskRequest(classroom_id=CLASSROOM, student_id=student)
                held.append(await stub.SampleTask(request))

            async def report() -> bool:
                """Report the held tasks (one message), hold the next ones; whether
                the curriculum changed."""
                results = [
                    pb.EpisodeResult(task_id=task.task_id, reward=reward_of(task.values))
                    for task in held
                ]
                if share.batch == 1:
                    await call.write(pb.RunEpisodesRequest(result=results[0]))
                    response = await call.read()
                    held[0] = response.task
                else:
                    batch = pb.EpisodeResults(results=results)
                    await call.write(pb.RunEpisodesRequest(results=batch))
                    response = await call.read()
                    held[:] = [answer.task for answer in response.answers]
                return bool(response.curriculum_changed)

            for _ in range(max(1, warmup // share.batch)):
                await report()
            warmed += 1
            if warmed == len(share.students):
                all_warm.set()
            await go.wait()
            loop = asyncio.get_running_loop()
            due = share.first_due(index, loop.time())
            for _ in range(share.episodes // share.batch):
                wait_s, due = share.pace(due, loop.time())
                await asyncio.sleep(wait_s)
                t0 = time.perf_counter()
                changed = await report()
                # One entry per report, each with its message's latency.
                results.extend([(time.perf_counter() - t0, changed)] * share.batch)
            await call.done_writing()

        tasks = [
            asyncio.create_task(student_loop(i, s, w))
            for i, (s, w) in enumerate(zip(share.students, share.warmups, strict=True))
        ]
        await all_warm.wait()
        out.put(("ready", None))
        await asyncio.get_running_loop().run_in_executor(None, start.wait)
        cpu0 = time.process_time()
        go.set()
        await asyncio.gather(*tasks)
        cpu_s = time.process_time() - cpu0
        await channel.close()
        return cpu_s

    return results, asyncio.run(main())


def run_load(
    client: str,
    address: str,
    server_pid: int,
    n_students: int,
    processes: int,
    warmup: int,
    episodes: int,
    stagger: int,
    rate: float = 0.0,
    counters: Callable[[], dict[str, float]] | None = None,
    batch: int = 1,
):
    """Each student warms up ``warmup`` + a share of ``stagger`` episodes, so that their
    refits (every ``stagger`` = fit_rate episodes) are spread in time as they would be for
    students that did not all start at the same instant. ``rate`` > 0 paces the students
    to that many reports per second in all (0: as fast as they can). ``counters`` (named
    CPU seconds, e.g. per server thread) are read when the timed part starts and ends;
    their differences come back as ``counted_s``."""
    interval_s = n_students / rate if rate > 0 else 0.0
    ctx = mp.get_context("spawn")
    start = ctx.Event()
    out = ctx.Queue()
    names = [f"s{i:03d}" for i in range(n_students)]
    warmups = [warmup + (i * stagger) // n_students for i in range(n_students)]
    workers = [
        ctx.Process(
            target=client_main,
            args=(
                client,
                address,
                names[p::processes],
                warmups[p::processes],
                episodes,
                interval_s,
                start,
                out,
                batch,
            ),
        )
        for p in range(processes)
    ]
    for worker in workers:
        worker.start()
    for _ in workers:
        assert out.get(timeout=600)[0] == "ready"
    server_cpu0 = process_tree_cpu_s(server_pid)
    counted0 = counters() if counters else {}
    t0 = time.perf_counter()
    start.set()
    results: list[tuple[float, bool]] = []
    client_cpu = 0.0
    for _ in workers:
        _, (chunk, cpu) = out.get(timeout=1800)
        results.extend(chunk)
        client_cpu += cpu
    elapsed = time.perf_counter() - t0
    server_cpu = process_tree_cpu_s(server_pid) - server_cpu0
    counted = counters() if counters else {}
    for worker in workers:
        worker.join()
    latencies = np.array([r[0] for r in results])
    refit = np.array([r[1] for r in results], dtype=bool)
    return {
        "reports": len(results),
        "seconds": elapsed,
        "rate": len(results) / elapsed,
        "p50_ms": 1e3 * float(np.percentile(latencies[~refit], 50)),
        "p99_ms": 1e3 * float(np.percentile(latencies[~refit], 99)),
        "max_ms": 1e3 * float(latencies[~refit].max()),
        "refits": int(refit.sum()),
        "refit_p50_ms": 1e3 * float(np.median(latencies[refit])) if refit.any() else float("nan"),
        "server_us": 1e6 * server_cpu / len(results),
        "client_us": 1e6 * client_cpu / len(results),
        **(
            {"counted_s": {k: v - counted0.get(k, 0.0) for k, v in counted.items()}}
            if counters
            else {}
        ),
    }


def setup_classroom(address: str, n_students: int, algorithm: str) -> None:
    from teacher_service.client import TeacherClient

    with TeacherClient(address, timeout=30) as client:
        client.wait_ready(30)
        client.create_classroom(CLASSROOM, LOW, HIGH, names=["stump_height", "stump_spacing"])
        for i in range(n_students):
            client.add_student(CLASSROOM, f"s{i:03d}", algorithm, seed=i)


# -- restart -----------------------------------------------------------------------------


def build_restart_db(path: Path, students: int, episodes: int, distinct: int) -> float:
    # (episodes includes the tail after the last snapshot; see --restart-tail)
    """Drive ``distinct`` real ALP-GMM students through the registry, then copy their rows."""
    from teacher_service.models import ClassroomSpec, TeacherSpec
    from teacher_service.registry import BlockingRegistry
    from teacher_service.registry.store import Store

    t0 = time.perf_counter()
    registry = BlockingRegistry(Store(str(path)))
    registry.create_classroom(ClassroomSpec(CLASSROOM, ("h", "s"), tuple(LOW), tuple(HIGH)))
    for i in range(distinct):
        sid = f"s{i:03d}"
        registry.add_student(CLASSROOM, sid, TeacherSpec("alp-gmm", i))
        task = registry.sample_task(CLASSROOM, sid)
        for _ in range(episodes):
            ack = registry.report_episode(
                CLASSROOM, sid, task.task_id, reward_of(task.values), None, True
            )
            assert ack.next is not None
            task = ack.next
    registry.close()
    with sqlite3.connect(path) as conn:
        rows = conn.execute("SELECT student_key, spec FROM students ORDER BY 1").fetchall()
        for i in range(distinct, students):
            source_key, spec = rows[i % distinct]
            key = i + 1
            conn.execute(
                "INSERT INTO students VALUES (?, ?, ?, ?, NULL)",
                (key, CLASSROOM, f"s{i:03d}", spec),
            )
            conn.execute(
                "INSERT INTO events SELECT ?, seq, kind, task_n, task, reward, next_n, request_id "
                "FROM events WHERE student_key = ?",
                (key, source_key),
            )
            conn.execute(
                "INSERT INTO snapshots SELECT ?, seq, state FROM snapshots WHERE student_key = ?",
                (key, source_key),
            )
        conn.execute(
            "UPDATE meta SET value = ? WHERE key = 'next_student_key'", (str(students + 1),)
        )
    return time.perf_counter() - t0


def time_restart(path: Path) -> dict[str, float]:
    from teacher_service.client import TeacherClient
    from teacher_service.registry import BlockingRegistry
    from teacher_service.registry.store import Store

    t0 = time.perf_counter()
    registry = BlockingRegistry(Store(str(path)))
    load_s = time.perf_counter() - t0
    n = len(registry.get_classroom(CLASSROOM).students)
    registry.close()
    t0 = time.perf_counter()
    process, address = start_server(serve_command(path))
    with TeacherClient(address, timeout=60) as client:
        client.get_student(CLASSROOM, "s000")
    serve_s = time.perf_counter() - t0
    stop_server(process)
    return {"students": n, "registry_load_s": load_s, "serve_to_first_answer_s": serve_s}


def print_load(
    args: Any,
    scenarios: list[tuple[str, float]],
    results: list[dict],
    echoes: dict[str, list[dict]],
) -> None:
    print(
        f"\nload: {args.students} streaming students ({args.algorithm}), "
        f"{args.episodes} timed episodes each after {args.warmup}+ warm-up "
        f"(staggered over {args.stagger}), refit workers {args.refit_workers}, "
        f"{args.client_processes} client processes"
    )
    header = f"{'server':<18}{'client':<7}{'load':<12}{'reports/s':>10}{'p50 ms':>8}"
    header += f"{'p99 ms':>8}{'max ms':>8}{'refits':>7}{'refit p50':>10}"
    print(header + f"{'server us':>10}{'client us':>10}")
    for i, ((client, rate), result) in enumerate(zip(scenarios, results, strict=True)):
        load = f"paced {rate:.0f}/s" if rate > 0 else "saturated"
        rows = [("teacher service", result)]
        rows += [(f"grpcio echo {f}", echoes[f][i]) for f in ("sync", "aio")]
        for name, r in rows:
            print(
                f"{name:<18}{client:<7}{load:<12}{r['rate']:>10.0f}{r['p50_ms']:>8.2f}"
                f"{r['p99_ms']:>8.2f}{r['max_ms']:>8.2f}{r['refits']:>7}"
                f"{r['refit_p50_ms']:>10.1f}{r['server_us']:>10.0f}{r['client_us']:>10.0f}"
            )
        if rate == 0:
            best = max(echoes[f][i]["rate"] for f in ("sync", "aio"))
            print(
                f"  -> ratio teacher / faster echo ({client} client): {result['rate'] / best:.2f}"
            )
    print(
        "p50/p99/max exclude the reports that triggered a refit; server/client us = CPU "
        "microseconds per report (the server's includes its refit workers)"
    )


# -- main ----------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--students", type=int, default=64)
    parser.add_argument("--client-processes", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=50, help="episodes per student, untimed")
    parser.add_argument("--episodes", type=int, default=450, help="timed episodes per student")
    parser.add_argument("--algorithm", default="alp-gmm")
    parser.add_argument(
        "--rates",
        type=float,
        nargs="*",
        default=[500.0, 1000.0],
        help="offered reports/s of the paced runs (each student reports on a fixed "
        "schedule, with the sync client); none: skip them",
    )
    parser.add_argument(
        "--stagger",
        type=int,
        default=250,
        help="spread the students' warm-ups over this many episodes (ALP-GMM's fit_rate), "
        "so that refits are not all simultaneous; 0 puts every student in lock-step",
    )
    parser.add_argument(
        "--refit-workers", type=int, default=1, help="classroom serve --refit-workers"
    )
    parser.add_argument("--restart-students", type=int, default=100)
    parser.add_argument("--restart-episodes", type=int, default=20_000)
    parser.add_argument("--restart-distinct", type=int, default=1)
    parser.add_argument(
        "--restart-tail",
        type=int,
        default=249,
        help="episodes after the last refit/snapshot, replayed at restart (249: the longest "
        "an ALP-GMM student with fit_rate 250 can need)",
    )
    parser.add_argument("--skip-load", action="store_true")
    parser.add_argument("--skip-restart", action="store_true")
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument(
        "--clients",
        nargs="+",
        choices=("sync", "aio"),
        default=["sync", "aio"],
        help="load generators for the saturated runs (the paced run uses sync)",
    )
    parser.add_argument("--echo-server", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo_server:
        echo_main(*args.echo_server)
        return
    limit_threads(1, include_torch=False)
    if args.quick:
        args.students, args.warmup, args.episodes = 8, 10, 100
        args.restart_students, args.restart_episodes = 10, 600
    print(f"machine: {os.cpu_count()} CPUs; client and servers on this machine (loopback)")
    with tempfile.TemporaryDirectory() as folder:
        if not args.skip_load:
            shape = (
                args.students,
                args.client_processes,
                args.warmup,
                args.episodes,
                args.stagger,
            )
            scenarios = [(client, 0.0) for client in args.clients]
            scenarios += [("sync", rate) for rate in args.rates if rate > 0]
            echoes: dict[str, list[dict]] = {}
            for flavour in ("sync", "aio"):
                echo, address = start_echo(flavour)
                try:
                    echoes[flavour] = [
                        run_load(client, address, echo.pid, *shape, rate)
                        for client, rate in scenarios
                    ]
                finally:
                    echo.send_signal(signal.SIGTERM)
                    echo.wait(30)
            db = Path(folder) / "load.db"
            server, address = start_server(
                serve_command(db, "--refit-workers", str(args.refit_workers))
            )
            try:
                setup_classroom(address, args.students, args.algorithm)
                results = [
                    run_load(client, address, server.pid, *shape, rate)
                    for client, rate in scenarios
                ]
            finally:
                stop_server(server)
            print_load(args, scenarios, results, echoes)
        if not args.skip_restart:
            db = Path(folder) / "restart.db"
            build_s = build_restart_db(
                db,
                args.restart_students,
                args.restart_episodes + args.restart_tail,
                args.restart_distinct,
            )
            size_mb = sum(os.path.getsize(p) for p in Path(folder).glob("restart.db*")) / 2**20
            timing = time_restart(db)
            print(
                f"\nrestart: {timing['students']:.0f} students x {args.restart_episodes} "
                f"episodes + {args.restart_tail} to replay after the last snapshot "
                f"({size_mb:.0f} MiB, built in {build_s:.0f} s)"
            )
            print(f"  registry reload (snapshots + log tail): {timing['registry_load_s']:.2f} s")
            print(
                f"  classroom serve, start to first answer: "
                f"{timing['serve_to_first_answer_s']:.2f} s"
            )


if __name__ == "__main__":
    main()

"""Server CPU per ALP-GMM report: this checkout against another, and the asyncio echo.

    .venv/bin/python benchmarks/service_load/ab_cpu.py OTHER_ROOT [--rounds 3]

OTHER_ROOT is a checkout of the code to compare with (e.g. ``git worktree add
/tmp/base <commit>``); its server runs with this checkout's interpreter and
``PYTHONPATH=OTHER_ROOT``. Each round runs, one after the other, the saturated asyncio
load of ``benchmarks/teacher_service_load.py`` (64 ALP-GMM students, 300 timed episodes
each, refit worker 1) against this checkout's ``classroom serve``, the other one's, and
grpc's asyncio echo server, and prints each one's figures. The order rotates from
round to round, so that a change of the machine's load falls on every server alike.

Server CPU (user + system, the server and its refit worker processes, from /proc) per
report is the figure: unlike wall time, it does not grow when other processes take the
cores. It is printed per round and as the median of the rounds, with the ratios
this / other and this / echo. ``refit_share`` is the part of it spent fitting GMMs in
the refit worker: work the echo server has no counterpart for.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from benchmarks import teacher_service_load as bench  # noqa: E402
from student_worker.hardware import describe  # noqa: E402
from teacher_service.threads import limit_threads  # noqa: E402

SHAPE = (64, 2, 50, 300, 250)
"""students, client processes, warm-up episodes, timed episodes, stagger (fit_rate)."""


def own_cpu_s(pid: int) -> float:
    """CPU seconds of process ``pid`` alone (its threads, not its children)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_teacher(root: Path) -> dict[str, float]:
    """The load against one checkout's server; ``refit_share`` is the part of the server's
    CPU spent in its refit worker process (GMM fits), over the whole run."""
    db = Path(tempfile.mkdtemp()) / "load.db"
    server, address = bench.start_server(bench.serve_command(db, "--refit-workers", "1"), root)
    try:
        bench.setup_classroom(address, SHAPE[0], "alp-gmm")
        tree0, own0 = bench.process_tree_cpu_s(server.pid), own_cpu_s(server.pid)
        result = bench.run_load("aio", address, server.pid, *SHAPE)
        tree, own = bench.process_tree_cpu_s(server.pid) - tree0, own_cpu_s(server.pid) - own0
        return {**result, "refit_share": (tree - own) / tree}
    finally:
        bench.stop_server(server)


def run_echo() -> dict[str, float]:
    echo, address = bench.start_echo("aio")
    try:
        return bench.run_load("aio", address, echo.pid, *SHAPE)
    finally:
        echo.terminate()
        echo.wait(30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("other", type=Path, help="the checkout to compare with")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    limit_threads(1, include_torch=False)
    print(describe())
    print(f"this: {ROOT}  other: {args.other.resolve()}  load shape: {SHAPE}")
    runs = {"this": lambda: run_teacher(ROOT), "other": lambda: run_teacher(args.other)}
    runs["echo"] = run_echo
    order = list(runs)
    cpu: dict[str, list[float]] = {name: [] for name in runs}
    for round_ in range(args.rounds):
        for name in order[round_ % 3 :] + order[: round_ % 3]:
            result = runs[name]()
            cpu[name].append(result["server_us"])
            shown = {k: round(v, 2) for k, v in result.items()}
            print(f"round {round_ + 1} {name:5} {shown}  load {os.getloadavg()[0]:.1f}", flush=True)
    median = {name: statistics.median(values) for name, values in cpu.items()}
    print("median server us/report:", {k: round(v, 1) for k, v in median.items()})
    print(
        f"this / other {median['this'] / median['other']:.2f}, "
        f"this / echo {median['this'] / median['echo']:.2f}, "
        f"other / echo {median['other'] / median['echo']:.2f}"
    )


if __name__ == "__main__":
    main()

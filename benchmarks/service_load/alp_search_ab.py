"""ALP search of another checkout's ``ALPHistory`` against this one's: CPU per report.

    .venv/bin/python benchmarks/service_load/alp_search_ab.py OTHER_ROOT

Both modules are loaded from their files into this process, then run interleaved, three
times each, on the same uniform 2-D tasks: a history of ``n`` points, then ``m`` reports
(ALP, then add, as ALP-GMM does per report). Prints the minimum CPU microseconds per
report of each.
"""

import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

THIS = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(THIS))

from student_worker.hardware import describe  # noqa: E402

MODULE = "teacher_service/teachers/alp.py"


def load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cpu_us_per_report(module: ModuleType, tasks: np.ndarray, rewards: np.ndarray, n: int) -> float:
    history = module.ALPHistory(tasks.shape[1])
    for i in range(n):
        history.add(tasks[i], rewards[i], 0.0)
    t0 = time.process_time()
    for i in range(n, len(tasks)):  # one report: its ALP, then it joins the history
        history.add(tasks[i], rewards[i], history.alp(tasks[i], rewards[i]))
    return (time.process_time() - t0) / (len(tasks) - n) * 1e6


def main() -> None:
    print(describe())
    modules = {"other": load(Path(sys.argv[1]) / MODULE, "alp_other")}
    modules["this"] = load(THIS / MODULE, "alp_this")
    rng = np.random.default_rng(0)
    for n, m in ((100, 400), (400, 500), (900, 100), (3000, 1000)):
        tasks, rewards = rng.uniform([0, 0], [3, 6], size=(n + m, 2)), rng.random(n + m)
        times: dict[str, list[float]] = {name: [] for name in modules}
        for _ in range(3):
            for name, module in modules.items():
                times[name].append(cpu_us_per_report(module, tasks, rewards, n))
        best = {name: round(min(values), 1) for name, values in times.items()}
        print(f"history {n} -> {n + m}: CPU us per report (ALP + add), min of 3: {best}")


if __name__ == "__main__":
    main()

"""Experiments on object storage: a two-node Ray cluster whose nodes share only S3.

A real S3-compatible server (moto, loopback), a real ``ray.cluster_utils.Cluster`` (a
head without CPUs and two one-CPU worker nodes) and the embedded teacher server. Each
node keeps its run folders in a local folder of its own (the scratch folder is per Ray
node), so a run resumed on the other node has nothing but what it downloads.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import threading
import time

import pytest

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

from orchestration.cli import main as classroom  # noqa: E402
from orchestration.experiment import RunOptions, run_experiment  # noqa: E402
from orchestration.progress import Progress  # noqa: E402
from orchestration.spec import spec_from_dict  # noqa: E402
from student_worker.run_folder import RunFolder  # noqa: E402
from student_worker.storage import MANIFEST, Storage  # noqa: E402
from tests.s3_server import BUCKET, s3_server  # noqa: E402

pytestmark = pytest.mark.slow

SPEC = {
    "name": "toy-s3",
    "student": "toy",
    "conditions": ["alp-gmm", "again-r fine-tune"],
    "seeds": 1,
    "budget": 1000,
    "eval_every": 100,
    "checkpoint_every": 100,
    "toy": {"max_competence": 10, "mastery_threshold": 7},
}


@pytest.fixture(scope="module")
def cluster():
    """S3 first, its credentials in the environment the Ray nodes inherit."""
    with s3_server() as env:
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
        for _ in range(2):
            cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        try:
            yield cluster
        finally:
            ray.shutdown()
            cluster.shutdown()
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def _run(uri: str | None, out, **kw):
    options = RunOptions(
        out=out, storage=uri, progress=Progress(io.StringIO(), False), poll_s=0.2, **kw
    )
    return run_experiment(spec_from_dict(SPEC), options)


@pytest.fixture(scope="module")
def uninterrupted(cluster, tmp_path_factory):
    """The reference: the same experiment in a local folder, nothing killed."""
    out = tmp_path_factory.mktemp("local")
    outcome = _run(None, out)
    assert outcome.ok, outcome.failed
    return out, outcome


def _journal(folder: RunFolder) -> list[tuple[str, list[float], float]]:
    return [(r["task_id"], r["task"], r["reward"]) for r in folder.read_journal()]


def _scratch_nodes(storage: Storage) -> dict[str, set[str]]:
    """Node folder -> the runs it trains (a local run folder with a checkpoint; a second
    run's node also holds the first run's downloaded ``half/``, nothing else of it)."""
    root = storage.scratch(None).parent
    return {
        node.name: {p.name for p in (node / "runs").glob("*") if (p / "checkpoint").is_dir()}
        for node in (root.iterdir() if root.is_dir() else [])
    }


def test_a_toy_experiment_on_s3_completes_and_its_report_reads_from_s3(
    cluster, uninterrupted, tmp_path, capsys
):
    uri = f"s3://{BUCKET}/studies/complete"
    storage = Storage(uri)
    try:
        outcome = _run(uri, tmp_path / "copy")
        assert outcome.ok, outcome.failed
        assert outcome.summary == uninterrupted[1].summary  # the toy is deterministic
        for name in ("experiment.toml", "results.json", "results.md"):
            assert storage.read(name) is not None
        # Both nodes trained (the last stages ran side by side, one CPU each), and a
        # stage that ended left nothing on its node's disk: S3 holds it all.
        nodes = {
            json.loads(p.read_text())["node_id"]
            for p in (tmp_path / "copy" / "runs").glob("*/worker.json")
        }
        assert len(nodes) == 2
        assert all(not runs for runs in _scratch_nodes(storage).values())

        capsys.readouterr()
        storage.delete("report.md")
        assert classroom(["report", uri]) == 0
        table = capsys.readouterr().out
        assert "again-r fine-tune" in table and "alp-gmm" in table
        report = storage.read("report.md")
        assert report is not None and b"all 2 runs finished" in report
        assert storage.list("figures")  # the figures went up with it
    finally:
        shutil.rmtree(storage.scratch(None).parent, ignore_errors=True)


def test_a_node_killed_mid_run_its_run_resumes_on_the_other_node_from_s3(
    cluster, uninterrupted, tmp_path
):
    uri = f"s3://{BUCKET}/studies/killed"
    storage = Storage(uri)
    first = "alp-gmm.s00"
    killed: list[str] = []

    def kill_the_first_runs_node() -> None:
        """Once the first run has a snapshot past 150 episodes, and before its K/2
        (500): remove the node it runs on, without a graceful stop."""
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            manifest = storage.read_json(f"runs/{first}/{MANIFEST}")
            if manifest is not None and manifest["state"]["used"] >= 150:
                break
            time.sleep(0.05)
        else:
            return
        for node, runs in _scratch_nodes(storage).items():
            if first in runs:
                victim = next(n for n in cluster.worker_nodes if n.node_id.startswith(node))
                killed.append(node)
                cluster.remove_node(victim, allow_graceful=False)
                return

    killer = threading.Thread(target=kill_the_first_runs_node, daemon=True)
    killer.start()
    try:
        outcome = _run(uri, tmp_path / "copy")
        killer.join(timeout=60)
        assert killed, "the first run finished before a node could be killed"
        assert outcome.ok, outcome.failed
        # Identical to the uninterrupted run: the scores, and every task and reward.
        assert outcome.summary == uninterrupted[1].summary
        local = uninterrupted[0] / "runs"
        for run in ("alp-gmm.s00", "again-r-ft.s00"):
            copy = RunFolder(tmp_path / "copy" / "runs" / run)
            assert _journal(copy) == _journal(RunFolder(local / run))
        worker = json.loads((tmp_path / "copy" / "runs" / first / "worker.json").read_text())
        assert worker["attempt"] >= 2 and not worker["node_id"].startswith(killed[0])
    finally:
        cluster.add_node(num_cpus=1)  # two worker nodes again, for whatever runs next
        cluster.wait_for_nodes()
        shutil.rmtree(storage.scratch(None).parent, ignore_errors=True)

"""The orchestrator on a two-node Ray cluster (``ray.cluster_utils.Cluster``, 1 CPU each).

Both nodes take runs; a worker on either node reaches the embedded teacher server over
loopback (the simulated nodes share this machine).
"""

from __future__ import annotations

import io
import json

import pytest

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

from orchestration.experiment import RunOptions, run_experiment  # noqa: E402
from orchestration.graph import build_run_graph  # noqa: E402
from orchestration.progress import Progress  # noqa: E402
from orchestration.ray_start import start_ray  # noqa: E402
from orchestration.spec import spec_from_dict  # noqa: E402


@pytest.fixture(scope="module")
def two_nodes():
    def start() -> Cluster:
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        return cluster

    cluster = start_ray(start)
    yield cluster
    ray.shutdown()
    cluster.shutdown()


def test_runs_spread_over_both_nodes_and_finish(two_nodes, tmp_path):
    spec = spec_from_dict(
        {
            "name": "toy-cluster",
            "student": "toy",
            "conditions": ["alp-gmm", "in-t", "again-p fine-tune", "random", "oracle"],
            "seeds": 2,
            "budget": 600,
            "eval_every": 100,
            "checkpoint_every": 100,
            "toy": {"max_competence": 10, "mastery_threshold": 7},
        }
    )
    outcome = run_experiment(
        spec, RunOptions(out=tmp_path, progress=Progress(io.StringIO(), False), poll_s=0.2)
    )
    assert outcome.ok, outcome.failed
    assert outcome.slots == 2
    graph = build_run_graph(spec)
    assert sorted(outcome.done) == sorted(graph.stages)
    nodes = {
        json.loads((tmp_path / "runs" / run_id / "worker.json").read_text())["node_id"]
        for run_id in graph.runs
    }
    assert len(nodes) == 2

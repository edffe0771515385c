"""The experiment page's data (``classroom run --http``): stages, test-score curves and
Table 1 as it fills, read from the run folders, and its page in the dashboard."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from orchestration.dashboard_feed import ExperimentFeed
from orchestration.experiment import _write_run_json
from orchestration.graph import build_run_graph
from orchestration.layout import ExperimentFolder
from orchestration.spec import spec_from_dict, spec_to_toml
from teacher_service.dashboard.pages import markdown_table
from teacher_service.server import create_server
from tests.teacher_service.dashboard_support import EventStream, get

SPEC = """
name = "feed"
student = "toy"
conditions = ["alp-gmm", "random"]
seeds = 1
budget = 1000
eval_every = 250
checkpoint_every = 250
"""


def _experiment(tmp_path: Path) -> ExperimentFeed:
    spec = spec_from_dict(tomllib.loads(SPEC))
    graph = build_run_graph(spec)
    out = ExperimentFolder(tmp_path / "out")
    out.path.mkdir(parents=True)
    out.spec_file.write_text(spec_to_toml(spec))
    for run in graph.runs.values():
        _write_run_json(out, run)
    folder = out.run("random.s00")
    folder.progress.write_text(json.dumps({"episodes": 500, "used": 500, "score": 2.0}))
    rows = [{"episodes": u, "used": u, "score": s} for u, s in ((0, 0.0), (250, 1.0), (500, 2.0))]
    folder.metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return ExperimentFeed(spec, graph, out)


def test_snapshot_reads_the_run_folders(tmp_path: Path) -> None:
    snapshot = _experiment(tmp_path).snapshot()
    states = {s["key"]: (s["state"], s["used"], s["cost"]) for s in snapshot["stages"]}
    assert states["random.s00:baseline"] == ("running", 500, 1000)
    assert all(state == "queued" for k, (state, _, _) in states.items() if "alp-gmm" in k)
    assert snapshot["curves"] == [
        {
            "run_id": "random.s00",
            "condition": "random",
            "used": [0, 250, 500],
            "score": [0.0, 1.0, 2.0],
        }
    ]
    table = markdown_table(snapshot["table"])
    assert "<table>" in table and "random" in table


def test_experiment_page_streams_the_snapshot(tmp_path: Path) -> None:
    server, _ = create_server("127.0.0.1:0", http="127.0.0.1:0")
    server.start()
    try:
        url = server.dashboard.url
        assert get(url + "experiment")[0] == 404  # no experiment yet
        server.dashboard.set_experiment(_experiment(tmp_path))
        status, _, body = get(url + "experiment")
        assert status == 200 and 'data-stream="/stream/experiment"' in body
        assert 'href="/experiment"' in get(url)[2]
        stream = EventStream(url + "stream/experiment")
        try:
            parts = stream.wait_for(stream.updates)[0]
            bars = json.loads(json.dumps(parts["stages"]["figure"]))["data"][0]
            assert "random.s00:baseline" in bars["y"]
            assert parts["scores"]["figure"]["data"][0]["name"] == "random.s00"
            assert "<table>" in parts["table"]["html"]
            assert "feed</strong>: 3 stages" in parts["summary"]["html"]
        finally:
            stream.close()
    finally:
        server.stop()


def test_http_needs_the_embedded_teacher(tmp_path: Path) -> None:
    import pytest

    from orchestration.experiment import RunOptions, _Teacher

    spec = spec_from_dict(tomllib.loads(SPEC))
    options = RunOptions(out=tmp_path, teacher="127.0.0.1:1", http="0")
    with pytest.raises(ValueError, match="classroom serve --http"):
        _Teacher(spec, options)

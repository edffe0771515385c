"""The README's Ray Jobs flow, as a user runs it from a fresh install, on loopback.

``ray start --head`` (Ray's dashboard, from the ``cluster`` extra), with Ray 2.60's token
authentication; ``classroom serve``; ``ray job submit`` of a toy experiment kept in S3
(moto on loopback, credentials in the environment of ``ray start``, as the README says);
``classroom report`` of the URI. Everything runs on free loopback ports with its own temp
folder and its own token file (``RAY_AUTH_TOKEN_PATH``: the user's ``~/.ray/auth_token``
is never touched).

The head is stopped by ending the ``ray start --head --block`` process this test started
(which stops the processes it started), not by ``ray stop``: ``ray stop`` takes no
address and stops every Ray on the machine, someone else's too.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("ray.dashboard")

from student_worker.storage import Storage
from teacher_service.client import TeacherClient
from tests.s3_server import BUCKET, s3_server

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
EXPERIMENT = """\
name = "toy-jobs"
student = "toy"
conditions = ["alp-gmm", "random"]
seeds = 1
budget = 300
eval_every = 50
checkpoint_every = 50

[toy]
max_competence = 10
mastery_threshold = 7
"""


def _free_ports(n: int) -> list[int]:
    sockets = [socket.socket() for _ in range(n)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in sockets]
    finally:
        for s in sockets:
            s.close()


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """End a process group this test started (SIGTERM, then SIGKILL)."""
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


def _wait_for_dashboard(url: str, env: dict[str, str], head: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if head.poll() is not None:
            raise RuntimeError(f"ray start --head exited with {head.returncode}")
        done = subprocess.run(
            [str(BIN / "ray"), "job", "list", "--address", url],
            env=env,
            capture_output=True,
            timeout=60,
        )
        if done.returncode == 0:
            return
        time.sleep(2)
    raise TimeoutError(f"the Ray dashboard at {url} did not answer")


@pytest.fixture()
def s3_env(monkeypatch):
    with s3_server() as env:
        for key, value in env.items():
            monkeypatch.setenv(key, value)
        yield env


def test_ray_jobs_flow_from_the_readme(tmp_path, s3_env):
    # A short temp folder: Ray's Unix sockets live under it (108-character limit).
    ray_tmp = Path(tempfile.mkdtemp(prefix="rj-", dir="/tmp"))
    token_file = tmp_path / "auth_token"
    token_file.write_text(secrets.token_hex(32))
    uri = f"s3://{BUCKET}/studies/toy-jobs"
    env = {
        **os.environ,  # the S3 credentials and endpoint among them
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        "RAY_AUTH_MODE": "token",  # on every node and where jobs are submitted
        "RAY_AUTH_TOKEN_PATH": str(token_file),
    }
    gcs, dashboard, client_port, agent, agent_grpc, runtime_env, metrics, teacher = _free_ports(8)
    url = f"http://127.0.0.1:{dashboard}"
    work = tmp_path / "job"
    work.mkdir()
    (work / "toy-jobs.toml").write_text(EXPERIMENT)

    head = subprocess.Popen(
        [
            str(BIN / "ray"), "start", "--head", "--block",
            "--node-ip-address", "127.0.0.1", "--port", str(gcs),
            "--dashboard-host", "127.0.0.1", "--dashboard-port", str(dashboard),
            "--ray-client-server-port", str(client_port),
            "--dashboard-agent-listen-port", str(agent),
            "--dashboard-agent-grpc-port", str(agent_grpc),
            "--runtime-env-agent-port", str(runtime_env),
            "--metrics-export-port", str(metrics),
            "--temp-dir", str(ray_tmp), "--num-cpus", "2", "--disable-usage-stats",
        ],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    serve = None
    try:
        _wait_for_dashboard(url, env, head)
        # Without the token mode, the cluster refuses the client.
        no_auth = {k: v for k, v in env.items() if not k.startswith("RAY_AUTH")}
        refused = subprocess.run(
            [str(BIN / "ray"), "job", "list", "--address", url],
            env=no_auth,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert refused.returncode != 0
        assert "authentication" in (refused.stdout + refused.stderr).lower()

        serve = subprocess.Popen(
            [
                str(BIN / "classroom"), "serve", "--db", str(tmp_path / "teacher.sqlite"),
                "--address", f"127.0.0.1:{teacher}",
            ],
            env=env,
            start_new_session=True,
        )  # fmt: skip
        with TeacherClient(f"127.0.0.1:{teacher}", timeout=30) as client:
            client.wait_ready(timeout=60)

        submitted = subprocess.run(
            [
                str(BIN / "ray"), "job", "submit", "--address", url, "--working-dir", str(work),
                "--", "classroom", "run", "toy-jobs.toml", "--ray-address", "auto",
                "--teacher", f"127.0.0.1:{teacher}", "--storage", uri,
                "--out", str(tmp_path / "driver-copy"),
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=480,
        )  # fmt: skip
        assert submitted.returncode == 0, submitted.stdout[-3000:] + submitted.stderr[-3000:]
        assert "succeeded" in submitted.stdout.lower()
        storage = Storage(uri)
        results = json.loads(storage.read("results.json") or b"{}")
        assert set(results) == {"alp-gmm", "random"}

        storage.delete("report.md")
        report = subprocess.run(
            [str(BIN / "classroom"), "report", uri],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert report.returncode == 0, report.stderr
        assert b"all 2 runs finished" in (storage.read("report.md") or b"")
    finally:
        if serve is not None:
            _stop(serve)
        _stop(head)
        shutil.rmtree(ray_tmp, ignore_errors=True)

"""The teacher service load benchmark runs end to end on a tiny load (real servers)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


# Slow tier (the fast one stays under 10 minutes on 2 cores):
# quick load run: about 40 s on 2 loaded cores, benchmark plumbing only.
@pytest.mark.slow
def test_quick_load_and_restart_print_every_row():
    args = ["--quick", "--clients", "aio", "--rates", "200"]
    result = subprocess.run(
        [sys.executable, "benchmarks/teacher_service_load.py", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    out = result.stdout
    for server in ("teacher service", "grpcio echo sync", "grpcio echo aio"):
        assert len(re.findall(rf"^{server} +aio +saturated +\d+", out, re.M)) == 1, out
        assert len(re.findall(rf"^{server} +sync +paced 200/s +\d+", out, re.M)) == 1, out
    assert re.search(r"ratio teacher / faster echo \(aio client\): \d\.\d\d", out), out
    # A failed call in a client process would have ended the run with an error above.
    row = re.search(r"^teacher service +aio +saturated +(\d+)", out, re.M)
    assert row is not None and int(row.group(1)) > 0
    assert re.search(r"registry reload .*: \d+\.\d\d s", out), out
    assert re.search(r"start to first answer: \d+\.\d\d s", out), out

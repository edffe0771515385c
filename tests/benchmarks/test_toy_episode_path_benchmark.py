"""The toy episode path benchmark runs end to end on a tiny size (real service, real workers)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


# Slow tier (the fast one stays under 10 minutes on 2 cores):
# about 20 s on 2 loaded cores, benchmark plumbing only.
@pytest.mark.slow
def test_quick_run_prints_the_cpu_the_rates_and_the_ratio(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    result = subprocess.run(
        [sys.executable, "benchmarks/toy_episode_path.py", "--quick", "--json", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    text = result.stdout
    assert re.search(r"^CPU: .+, \d+ CPUs", text, re.M), text
    assert re.search(r"^\| toy worker \+ teacher service \| [\d,]+ episodes \|", text, re.M)
    assert re.search(r"^\| gRPC echo \(reference\) \| [\d,]+ round trips \|", text, re.M)
    assert re.search(r"^ratio toy path / echo: \d+\.\d{3}", text, re.M), text
    assert re.search(r"^CPU per toy episode / CPU per echo round trip: \d+\.\d\d", text, re.M)
    data = json.loads(out.read_text())
    toy = data["rounds"][0]["toy"]
    # Every episode of both workers went through the service: 2 x 300.
    assert toy["episodes"] == 600
    assert data["rounds"][0]["echo"]["episodes"] == 600
    assert data["ratio"] > 0

"""The object-storage cost benchmark runs end to end on a tiny size (real moto, real walker)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # about 45 s on 2 loaded cores (a walker, a moto process, 300k rows)
def test_a_tiny_run_uploads_only_what_changed_and_reports_the_overhead(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    small = ["--buffer", "300000", "--checkpoint-every", "40000", "--checkpoints", "2"]
    small += ["--compute-steps", "200", "--json", str(out)]
    result = subprocess.run(
        [sys.executable, "benchmarks/storage_upload.py", *small],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "worker overhead per 40,000 env steps" in result.stdout
    data = json.loads(out.read_text())
    assert data["hardware"] and data["steps_per_s"] > 0
    for target in ("moto", "local"):
        first, second = data["targets"][target]["checkpoints"]
        # 300k rows of 216 B are 8 blocks; 40k new rows touch 2 of them and the last
        # (the counters); agent.pt's 3 blocks change with its counters.
        assert first["uploaded_blocks"] == first["blocks"]
        assert 0 < second["uploaded_blocks"] < first["blocks"]
        assert second["raw_mb"] < 0.7 * first["raw_mb"]
        assert data["targets"][target]["overhead"] > 0

"""The SAC benchmarks run end to end on tiny budgets (the real runs are in the README)."""

from __future__ import annotations

import json

import pytest

from benchmarks import sac_speed, walker_learning


# Slow tier (the fast one stays under 10 minutes on 2 cores):
# about 20 s; the calibration tests cover the timed SAC path in the fast tier.
@pytest.mark.slow
def test_sac_speed_prints_its_table(capsys):
    code = sac_speed.main(
        ["--no-sb3", "--rounds", "1", "--cycles", "2", "--prefill", "1000", "--precisions", "bf16"]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "| ours bf16 |" in out and "env steps/s" in out


# Slow tier too: about 14 s, the same benchmark at the other settings.
@pytest.mark.slow
def test_sac_speed_times_whole_bursts_at_zoo_settings(capsys):
    args = ["--settings", "zoo", "--no-sb3", "--rounds", "1", "--cycles", "10"]
    assert sac_speed.main([*args, "--prefill", "300", "--precisions", "fp32"]) == 0
    out = capsys.readouterr().out
    assert "RL Zoo settings" in out and "x 64 gradient steps" in out and "CPU: " in out


@pytest.mark.slow
def test_walker_learning_writes_curves(tmp_path):
    args = ["--steps", "1100", "--eval-every", "550", "--eval-episodes", "1", "--seeds", "0"]
    assert walker_learning.main([*args, "--jobs", "2", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "walker_learning.json").read_text())
    assert {r["precision"] for r in results} == {"fp32", "bf16"}
    assert all(len(r["evals"]) == 2 for r in results)
    assert (tmp_path / "walker_learning.png").stat().st_size > 0
    assert walker_learning.main(["--plot-only", "--out", str(tmp_path)]) == 0

"""``classroom run``'s cost estimate: this machine's calibrated speed, or the constant we
measured on our CPU (and then a line that says so)."""

from __future__ import annotations

import json

from orchestration.cli import main
from orchestration.cli_run import CALIBRATION_CACHE_ENV, OUR_STEPS_MEASURED_ON, cost_estimate
from student_worker.calibration import Calibration
from student_worker.hardware import describe

FALLBACK = f"measured on {OUR_STEPS_MEASURED_ON}, not on this machine"


def test_a_walker_dry_run_calibrates_this_machine_once_then_reads_the_cache(tmp_path, capsys):
    cache = tmp_path / "calibration.json"
    command = ["run", "--preset", "quickstart", "--dry-run", "--calibration-cache", str(cache)]
    assert main(command) == 0
    err = capsys.readouterr().err
    assert "calibrating this machine's SAC speed" in err
    assert "env steps/s per CPU at this experiment's settings, measured on this machine: " in err
    assert f"{describe()}, calibrated in " in err
    assert FALLBACK not in err
    [entry] = json.loads(cache.read_text())["entries"].values()
    # The quickstart's own SAC, not the paper's: (64, 64), 64 gradient steps per 64 env steps.
    assert entry["key"]["hidden_sizes"] == [64, 64] and entry["key"]["batch_size"] == 256
    rate = entry["result"]["steps_per_s"]
    assert f"({rate:.0f} env steps/s per CPU" in err

    assert main(command) == 0
    err = capsys.readouterr().err
    assert "calibrating" not in err
    assert f"{describe()}, cached from {entry['result']['measured_at'][:10]})" in err


def test_the_cache_path_can_come_from_the_environment(tmp_path, capsys, monkeypatch):
    cache = tmp_path / "from-env.json"
    monkeypatch.setenv(CALIBRATION_CACHE_ENV, str(cache))
    assert main(["run", "--preset", "quickstart", "--dry-run"]) == 0
    assert "measured on this machine" in capsys.readouterr().err
    assert cache.is_file()


def test_no_calibrate_falls_back_to_our_constant_and_says_where_it_came_from(tmp_path, capsys):
    cache = tmp_path / "calibration.json"
    command = ["run", "--preset", "quickstart", "--dry-run", "--no-calibrate"]
    assert main([*command, "--calibration-cache", str(cache)]) == 0
    err = capsys.readouterr().err
    assert "env steps/s per CPU at the paper's settings, measured on an AMD EPYC" in err
    assert f"{FALLBACK}; --no-calibrate)" in err
    assert "calibrat" not in err.replace("--no-calibrate", "")
    assert not cache.exists()


def test_toy_experiments_are_not_calibrated(tmp_path, capsys):
    cache = tmp_path / "calibration.json"
    command = ["run", "--preset", "toy-paper", "--dry-run", "--calibration-cache", str(cache)]
    assert main(command) == 0
    assert "estimated cost" not in capsys.readouterr().err
    assert not cache.exists()


def test_the_estimate_uses_the_measured_rate_and_precision():
    measured = Calibration(
        steps_per_s=100.0, env_steps_per_s=5000.0, agent_ms=0.1, update_ms=80.0,
        grad_steps_per_env_step=0.1, precision="bf16", machine="Some CPU (avx2; native bf16)",
        measured_at="2026-12-18T03:00:00+00:00", took_s=4.2, env_steps_timed=1000,
        updates_timed=24,
    )  # fmt: skip
    line = cost_estimate(36_000_000, 2.0, {"precision": "fp32"}, measured)
    assert "estimated cost: 200 CPU-hours for our SAC in bf16 on this machine (100 env" in line
    assert "measured on this machine: Some CPU (avx2; native bf16), calibrated in 4.2 s)" in line
    cached = Calibration.from_dict(measured.to_dict())
    assert "Some CPU (avx2; native bf16), cached from 2026-12-18)" in cost_estimate(
        36_000_000, 2.0, {}, cached
    )

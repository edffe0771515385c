"""The speed calibration: a real env and real gradient steps at tiny settings, and its cache.

Nothing here asserts on wall-clock time: whether a call measured is read from the flag it
returns, from the callback a measurement calls and from the cache file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from student_worker.calibration import (
    Budget,
    Calibration,
    CalibrationSettings,
    calibrated,
    default_cache_path,
    measure,
)
from student_worker.hardware import describe

TINY = CalibrationSettings(
    walker="short",
    hidden_sizes=(16, 16),
    batch_size=32,
    auto_entropy=False,
    precision="fp32",
    train_freq=10,
    gradient_steps=1,
    update_schedule="episode_end",
)
QUICK = Budget(
    env_steps=150, agent_steps=100, min_updates=2, max_updates=3, update_seconds=0.0,
    buffer_size=500,
)  # fmt: skip


class Measurements:
    """The ``on_measure`` callback: counts the measurements a call started."""

    def __init__(self) -> None:
        self.count = 0

    def __call__(self) -> None:
        self.count += 1


def entries(path: Path) -> dict[str, dict]:
    data = json.loads(path.read_text())
    assert data["format"] == 1
    return data["entries"]


def test_a_calibration_measures_a_positive_rate_and_records_what_it_measured():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        result = measure(TINY, QUICK)
        assert torch.get_num_threads() == 2, "the caller's thread setting comes back"
    finally:
        torch.set_num_threads(before)
    assert result.steps_per_s > 0 and result.env_steps_per_s > 0
    assert result.agent_ms > 0 and result.update_ms > 0
    assert not result.cached
    assert (result.precision, result.machine) == ("fp32", describe())
    assert result.grad_steps_per_env_step == pytest.approx(0.1)
    assert result.env_steps_timed == 150 and 2 <= result.updates_timed <= 3
    # The rate is the env, the agent and the schedule's share of a gradient step.
    step_ms = 1e3 / result.env_steps_per_s + result.agent_ms + 0.1 * result.update_ms
    assert result.steps_per_s == pytest.approx(1e3 / step_ms)
    assert result.steps_per_s < result.env_steps_per_s
    assert Calibration.from_dict(result.to_dict()) == dataclasses.replace(result, cached=True)


def test_the_second_call_comes_from_the_cache_and_other_settings_miss(tmp_path):
    path = tmp_path / "deep" / "calibration.json"
    measured = Measurements()
    first = calibrated(TINY, path, QUICK, on_measure=measured)
    assert not first.cached and measured.count == 1
    stored = path.read_text()
    [entry] = entries(path).values()
    assert entry["key"]["cpu_model"] and entry["key"]["precision"] == "fp32"
    assert entry["result"]["steps_per_s"] == first.steps_per_s

    second = calibrated(TINY, path, QUICK, on_measure=measured)
    assert second.cached and measured.count == 1, "a hit measures nothing"
    assert second == dataclasses.replace(first, cached=True)
    assert path.read_text() == stored, "a hit writes nothing"

    bigger = dataclasses.replace(TINY, batch_size=64)
    third = calibrated(bigger, path, QUICK, on_measure=measured)
    assert not third.cached and measured.count == 2
    assert len(entries(path)) == 2
    assert calibrated(TINY, path, QUICK, on_measure=measured).cached, "the first entry stays"


@pytest.mark.parametrize(
    "content",
    [
        "{not json",
        "\x00\xff garbage",
        '["a list"]',
        '{"format": 1, "entries": "not a dict"}',
        None,  # an entry for the key whose result is broken (written by the test)
    ],
)
def test_a_corrupt_cache_file_is_measured_anew_and_replaced(tmp_path, content):
    path = tmp_path / "calibration.json"
    if content is None:
        calibrated(TINY, path, QUICK)
        data = json.loads(path.read_text())
        [entry] = data["entries"].values()
        entry["result"]["steps_per_s"] = "fast"
        path.write_text(json.dumps(data))
    else:
        path.write_text(content)
    measured = Measurements()
    result = calibrated(TINY, path, QUICK, on_measure=measured)
    assert not result.cached and measured.count == 1
    [entry] = entries(path).values()
    assert entry["result"]["steps_per_s"] == result.steps_per_s
    assert calibrated(TINY, path, QUICK, on_measure=measured).cached


def test_no_cache_path_measures_every_time():
    measured = Measurements()
    assert not calibrated(TINY, None, QUICK, on_measure=measured).cached
    assert not calibrated(TINY, None, QUICK, on_measure=measured).cached
    assert measured.count == 2


def test_records_that_are_not_calibrations_are_refused():
    good = {
        "steps_per_s": 100.0, "env_steps_per_s": 5000, "agent_ms": 0.1, "update_ms": 80.0,
        "grad_steps_per_env_step": 0.1, "precision": "fp32", "machine": "m",
        "measured_at": "2026-12-18T03:00:00+00:00", "took_s": 4.0, "env_steps_timed": 1000,
        "updates_timed": 24,
    }  # fmt: skip
    loaded = Calibration.from_dict(good)
    assert loaded.cached and loaded.measured_on == "2026-12-18"
    assert isinstance(loaded.env_steps_per_s, float)
    for bad in (
        {**good, "steps_per_s": 0.0},
        {**good, "updates_timed": 2.5},
        {**good, "took_s": True},
        {**good, "machine": None},
        {**good, "extra": 1},
        {k: v for k, v in good.items() if k != "precision"},
    ):
        with pytest.raises((TypeError, ValueError)):
            Calibration.from_dict(bad)


def test_settings_come_from_the_experiment_with_the_precision_of_this_machine(monkeypatch):
    from student_worker import hardware

    paper = CalibrationSettings.from_sac({}, "default")
    assert (paper.hidden_sizes, paper.batch_size, paper.grad_steps_per_env_step) == (
        (400, 300),
        1000,
        0.1,
    )
    zoo = CalibrationSettings.from_sac(
        {"update_schedule": "interleaved", "train_freq": 64, "gradient_steps": 64}, "short"
    )
    assert zoo.grad_steps_per_env_step == 1.0 and zoo.walker == "short"
    for flags, precision in (({"avx2"}, "fp32"), ({"avx512_bf16"}, "bf16")):
        monkeypatch.setattr(hardware, "cpu_flags", lambda flags=flags: frozenset(flags))
        assert CalibrationSettings.from_sac({}, "default").precision == precision
    assert CalibrationSettings.from_sac({"precision": "fp32"}, "default").precision == "fp32"
    with pytest.raises(ValueError, match="resolved precision"):
        dataclasses.replace(TINY, precision="auto")  # type: ignore[arg-type]


def test_the_default_cache_follows_xdg(tmp_path):
    home = tmp_path / "home"
    cache = tmp_path / "xdg"
    assert default_cache_path({"XDG_CACHE_HOME": str(cache)}, home) == (
        cache / "classroom" / "calibration.json"
    )
    expected = home / ".cache" / "classroom" / "calibration.json"
    assert default_cache_path({}, home) == expected
    assert default_cache_path({"XDG_CACHE_HOME": "relative/dir"}, home) == expected

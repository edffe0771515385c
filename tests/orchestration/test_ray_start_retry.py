"""The one retry of a Ray start that timed out (orchestration/ray_start.py), which
`classroom run` and the tests' Ray fixtures use."""

from __future__ import annotations

import subprocess

import pytest

from orchestration.ray_start import start_ray


def test_a_start_that_timed_out_is_cleaned_up_and_tried_once_more():
    tries: list[subprocess.Popen] = []

    def start() -> str:
        tries.append(subprocess.Popen(["sleep", "60"]))  # a raylet left by the failed try
        if len(tries) == 1:
            raise Exception("The current node timed out during startup. This could ...")
        return "started"

    try:
        assert start_ray(start) == "started"
        assert tries[0].wait(timeout=10) == -9  # killed by pid before the retry
        assert tries[1].poll() is None  # the second start's own process lives on
    finally:
        for process in tries:
            process.kill()
            process.wait()


def test_other_failures_are_not_retried():
    calls = []

    def start() -> None:
        calls.append(1)
        raise ValueError("num_cpus must be positive")

    with pytest.raises(ValueError, match="num_cpus"):
        start_ray(start)
    assert calls == [1]

"""The toy protocol benchmark runs end to end and prints every condition."""

import pytest

from benchmarks import toy_teachers


@pytest.mark.parametrize("backend", ["numpy", "sklearn"])
def test_small_protocol_prints_every_condition(capsys, tmp_path, backend):
    out = tmp_path / "scores.json"
    args = ["--seeds", "2", "--episodes", "1000", "--workers", "1", "--skip-costs"]
    code = toy_teachers.main([*args, "--json", str(out), "--gmm-backend", backend])
    assert code == 0
    table = capsys.readouterr().out
    for condition in toy_teachers.CONDITIONS:
        assert f"| {condition} |" in table
    assert out.exists()


def test_welch_marks():
    import numpy as np

    low = np.array([1.0, 2.0, 1.5, 1.2])
    high = low + 10
    assert toy_teachers.welch_mark(high, low) == "*"
    assert toy_teachers.welch_mark(low, high) == "-"
    assert toy_teachers.welch_mark(low + 0.01, low) == ""

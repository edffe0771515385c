"""The toy protocol benchmark runs end to end and prints every condition."""

from benchmarks import toy_teachers


def test_small_protocol_prints_every_condition(capsys, tmp_path):
    out = tmp_path / "scores.json"
    code = toy_teachers.main(
        ["--seeds", "2", "--episodes", "1000", "--workers", "1", "--skip-costs", "--json", str(out)]
    )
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

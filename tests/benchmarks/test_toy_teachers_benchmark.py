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


def test_compare_backends_runs_both_on_the_same_seeds(capsys, tmp_path):
    import json

    out = tmp_path / "scores.json"
    args = ["--seeds", "2", "--episodes", "600", "--workers", "1", "--skip-costs"]
    assert toy_teachers.main([*args, "--compare-backends", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "GMM backend numpy:" in text and "GMM backend sklearn:" in text
    assert "| condition | numpy at E | sklearn at E | numpy − sklearn (mean ± SE) |" in text
    for condition in toy_teachers.CONDITIONS:
        assert text.count(f"| {condition} |") == 3  # both tables and the comparison
    assert "sign test over the 15 conditions' mean differences" in text
    assert "mean absolute difference of the condition means" in text
    raw = json.loads(out.read_text())
    assert set(raw) == {"numpy", "sklearn"} and len(raw["numpy"]) == len(raw["sklearn"]) == 2


def test_backend_comparison_statistics():
    """Known inputs: numpy one point lower on every seed of every two-stage condition."""
    import numpy as np

    rng = np.random.default_rng(0)
    sklearn_runs, numpy_runs = [], []
    for _ in range(10):
        base = {c: (float("nan"), float(rng.uniform(10, 30))) for c in toy_teachers.CONDITIONS}
        sklearn_runs.append(base)
        numpy_runs.append(
            {
                c: (h, e - 1.0 if c.split(" ")[0] in toy_teachers.SECOND_RUNS else e)
                for c, (h, e) in base.items()
            }
        )
    text = toy_teachers.format_backend_comparison(numpy_runs, sklearn_runs)
    assert "| -1.00 ± 0.00 | 0/10/0 |" in text
    # 12 of 12 negative: two-sided binomial p = 2 / 2**12.
    assert "over the twelve two-stage conditions: 0 +, 12 −, p = 0.00" in text
    assert "over every non-zero per-seed difference: 0 +, 120 −, p = 0.00" in text
    assert "mean absolute difference of the condition means: 0.80 points (largest 1.00)" in text
    assert toy_teachers._sign_test(np.array([1.0, -1.0, 0.0])) == (1, 1, 1.0)

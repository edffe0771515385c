"""The GMM refit speed benchmark runs end to end on a tiny size and prints both rows."""

from benchmarks import gmm_fit_speed


def test_tiny_run_prints_speed_and_quality(capsys):
    assert gmm_fit_speed.main(["--windows", "2", "--repeats", "1"]) == 0
    table = capsys.readouterr().out
    assert "| toy ALP-GMM run, 250 x 3 |" in table
    assert "| 5-D tasks, 250 x 6 |" in table
    assert table.count("x** |") == 2

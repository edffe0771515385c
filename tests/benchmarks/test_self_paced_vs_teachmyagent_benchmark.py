"""The Self-Paced comparison with TeachMyAgent runs end to end on a couple of short seeds.

It needs the TeachMyAgent checkout (absent in CI: the test skips there) and torch.
"""

import json

import pytest

from benchmarks import self_paced_vs_teachmyagent as bench

pytest.importorskip("torch")
# Slow tier: benchmark plumbing against an outside checkout (a development machine may
# have one); the fast tier stays under 10 minutes on 2 cores.
needs_mirror = pytest.mark.skipif(
    not bench.mirror_available(),
    reason=f"no TeachMyAgent checkout at {bench.MIRROR} (set TEACHMYAGENT_MIRROR)",
)
pytestmark = pytest.mark.slow


@needs_mirror
def test_every_setting_runs_and_is_reported(capsys, tmp_path):
    out = tmp_path / "scores.json"
    args = ["--seeds", "2", "--episodes", "400", "--workers", "1", "--json", str(out)]
    assert bench.main(args) == 0
    report = capsys.readouterr().out
    for setting in bench.SETTINGS:
        assert f"| {setting} | E = 400 |" in report
    scores = json.loads(out.read_text())
    assert set(scores) == set(bench.SETTINGS)
    for setting in bench.SETTINGS:
        assert len(scores[setting]["reference"]) == len(scores[setting]["ours"]) == 2


@needs_mirror
def test_the_parity_check_prints_both_precisions(capsys):
    assert bench.main(["--parity"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    for line, precision in zip(lines, bench.PRECISIONS, strict=True):
        assert line.startswith(f"same inputs, reference in {precision}: 22 updates, ")

"""The TeachMyAgent comparison runs end to end on a couple of short seeds.

It needs the TeachMyAgent checkout (absent in CI: the test skips there) and, for RIAC,
treelib (the ``bench`` extra).
"""

import importlib.util
import json

import pytest

from benchmarks import teachers_vs_teachmyagent as bench

# Slow tier: benchmark plumbing against an outside checkout (a development machine may
# have one); the fast tier stays under 10 minutes on 2 cores.
needs_mirror = pytest.mark.skipif(
    not bench.mirror_available(),
    reason=f"no TeachMyAgent checkout at {bench.MIRROR} (set TEACHMYAGENT_MIRROR)",
)


@needs_mirror
@pytest.mark.slow
def test_every_pairing_runs_and_is_reported(capsys, tmp_path):
    teachers = ["adr", "covar-gmm"]
    if importlib.util.find_spec("treelib") is not None:
        teachers.append("riac")
    out = tmp_path / "scores.json"
    args = ["--seeds", "2", "--episodes", "300", "--workers", "1", "--json", str(out)]
    assert bench.main([*args, "--teachers", ",".join(teachers)]) == 0
    report = capsys.readouterr().out
    for name in teachers:
        assert f"| {bench._pairing(name).name} |" in report
    scores = json.loads(out.read_text())
    assert set(scores) == set(teachers)
    for name in teachers:
        assert len(scores[name]["reference"]) == len(scores[name]["ours"]) == 2


@needs_mirror
@pytest.mark.slow
def test_the_reference_is_loaded_from_the_checkout_with_the_gym_shim(tmp_path):
    root = bench.extract_reference(tmp_path)
    assert (root / "TeachMyAgent/teachers/algos/adr.py").exists()
    assert (root / "gym/spaces/__init__.py").exists()


def test_every_pairing_names_a_registered_teacher():
    from teacher_service.teachers import TEACHER_NAMES

    assert {p.ours for p in bench.PAIRINGS} <= set(TEACHER_NAMES)

"""``classroom teachers`` lists every algorithm with its paper defaults."""

import json
import subprocess
import sys

from orchestration.cli import main
from teacher_service.teachers import TEACHER_NAMES


def test_lists_every_teacher_as_json(capsys):
    assert main(["teachers", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert list(table) == list(TEACHER_NAMES)
    assert table["alp-gmm"]["hyperparameters"]["rho"] == 0.1
    assert table["again-r"]["needs_prior"] is True
    assert table["random"]["needs_prior"] is False


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "orchestration.cli", "teachers"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    assert "in-r  (needs a prior)" in result.stdout
    assert "delta_lp = 0.1" in result.stdout

"""The pool-scale benchmark (issue 26) runs end to end on tiny sizes and prints its rows."""

from __future__ import annotations

import re

from benchmarks import pool_scale


def test_tiny_run_prints_every_size_and_the_assessments(capsys):
    args = ["--sizes", "20", "60", "--students", "2", "--returns", "2500"]
    assert pool_scale.main(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("CPU: ")
    for elders in ("20", "60"):
        assert re.search(rf"^\| {elders} \| [\d,]+ ms \| [\d,]+ ms \| [\d.]+x \|", out, re.M), out
    assert re.search(r"AddStudent at 60 vs 20 elders: [\d.]+x for 3x the elders", out), out
    assert re.search(r"^\| PRETEST \| 2,500 \|", out, re.M), out
    assert re.search(r"^\| FINAL \(joins the pool\) \| 2,500 \|", out, re.M), out

"""The pool-scale benchmark (issue 26) runs end to end on tiny sizes and prints its rows,
here with this checkout as its own ``--against`` (the A/B path)."""

from __future__ import annotations

import re

from benchmarks import pool_scale


def test_tiny_run_prints_every_size_both_checkouts_and_the_assessments(capsys):
    root = str(pool_scale.ROOT)
    args = ["--sizes", "20", "60", "--students", "2", "--returns", "2500", "--against", root]
    assert pool_scale.main(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("CPU: ")
    for elders in ("20", "60"):
        row = rf"^\| {elders} \| [\d,]+ ms \| [\d,]+ ms \| [\d.]+x \|"
        assert len(re.findall(row, out, re.M)) == 2, out
        assert re.search(rf"^  {elders} elders: AddStudent [\d.]+, restart [\d.]+$", out, re.M)
    assert len(re.findall(r"AddStudent at 60 vs 20 elders: [\d.]+x for 3x", out)) == 2, out
    for label in ("PRETEST", r"FINAL \(joins the pool\)"):
        assert len(re.findall(rf"\| {label} \| 2,500 \|", out)) == 2, out

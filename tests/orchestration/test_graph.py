"""The two-stage run graph: which runs exist, what they wait for, how they are seeded."""

from __future__ import annotations

import dataclasses

from orchestration.cli_run import load_preset
from orchestration.graph import build_run_graph, seed_sequence
from orchestration.scheduler import lower_bound
from orchestration.spec import Condition, spec_from_dict

BASE = {"name": "g", "student": "toy", "seeds": 2, "budget": 1000}


def test_per_seed_shape_of_the_full_table():
    spec = load_preset("toy-paper")
    graph = build_run_graph(dataclasses.replace(spec, seeds=(0, 1)))
    assert len(graph.runs) == 2 * 15
    stages = graph.stages
    # ALP-GMM: a first stage to K/2 with the milestone, then the rest to K.
    first, rest = stages["alp-gmm.s00:first"], stages["alp-gmm.s00:rest"]
    assert (first.stop_at, first.milestone, first.depends_on) == (spec.half, True, ())
    assert (rest.stop_at, rest.depends_on) == (spec.budget, ("alp-gmm.s00:first",))
    # Every IN/AGAIN run waits for its own seed's first run and lasts K/2.
    second = stages["again-r-ft.s01:second"]
    assert second.depends_on == ("alp-gmm.s01:first",) and second.cost == spec.half
    run = graph.runs["again-r-ft.s01"]
    assert run.prior_from == run.init_from == "alp-gmm.s01"
    assert graph.runs["again-r.s01"].init_from is None
    assert stages["random.s00:baseline"].depends_on == ()
    # The longest chain of stages (first K/2, then a K/2 second run) is K, as a baseline.
    costs = {key: float(stage.cost) for key, stage in stages.items()}
    assert lower_bound(graph, costs, slots=len(stages)) == spec.budget


def test_first_run_exists_without_being_reported():
    spec = spec_from_dict({**BASE, "conditions": ["in-p"]})
    graph = build_run_graph(spec)
    assert set(graph.stages) == {
        "alp-gmm.s00:first",
        "in-p.s00:second",
        "alp-gmm.s01:first",
        "in-p.s01:second",
    }
    assert not graph.runs["alp-gmm.s00"].reported
    assert graph.runs["alp-gmm.s00"].budget == 500


def test_seeds_are_derived_and_stable_under_other_conditions():
    small = build_run_graph(spec_from_dict({**BASE, "conditions": ["random"]}))
    large = build_run_graph(spec_from_dict({**BASE, "conditions": ["random", "again-t", "oracle"]}))
    assert small.runs["random.s01"] == large.runs["random.s01"]
    # A listed seed id gives the same run as the same id of a count.
    listed = build_run_graph(spec_from_dict({**BASE, "seeds": [1], "conditions": ["random"]}))
    assert listed.runs["random.s01"] == small.runs["random.s01"]
    # Toy: every condition of a seed faces the same grid; teachers differ.
    assert large.runs["random.s01"].learner_seed == large.runs["oracle.s01"].learner_seed
    assert large.runs["random.s01"].teacher_seed != large.runs["oracle.s01"].teacher_seed
    assert small.runs["random.s00"].learner_seed != small.runs["random.s01"].learner_seed
    assert seed_sequence(0, 3).spawn_key == (3,)


def test_walker_runs_get_their_own_learner_seeds():
    spec = spec_from_dict({**BASE, "student": "walker-short", "conditions": ["random", "oracle"]})
    graph = build_run_graph(spec)
    assert graph.runs["random.s00"].learner_seed != graph.runs["oracle.s00"].learner_seed
    assert graph.runs["random.s00"].condition == Condition("random")


def test_the_classroom_study_graph_elders_first_then_new_students_of_random_kinds():
    spec = load_preset("classroom-toy")
    graph = build_run_graph(spec)
    elders = [r for r in graph.runs.values() if r.elder]
    assert spec.classroom is not None
    count = len(spec.classroom.kinds) * spec.classroom.elders_per_kind
    assert len(elders) == count and {r.kind for r in elders} == {"r0", "r1", "r2", "r3"}
    assert all(not r.reported and r.condition.algorithm == "alp-gmm" for r in elders)
    elder_stages = sorted(k for k, s in graph.stages.items() if s.kind == "elder")
    assert len(elder_stages) == count
    for seed in spec.seeds:
        runs = [r for r in graph.runs.values() if r.seed_id == seed]
        assert len(runs) == 4 and len({r.kind for r in runs}) == 1, "one kind per seed"
        assert len({r.learner_seed for r in runs}) == 1, "the toy: one grid per seed"
    for stage in graph.stages.values():
        run = graph.runs[stage.run_id]
        if run.condition.is_classroom:
            assert stage.kind == "classroom" and sorted(stage.depends_on) == elder_stages
        elif not run.elder:
            assert stage.kind == "baseline" and stage.depends_on == ()
    kinds = [graph.runs[f"random.s{s:02d}"].kind for s in spec.seeds]
    assert len(set(kinds)) > 1, "kinds are drawn per seed"
    # The same root seed gives the same graph; another gives other seeds.
    assert build_run_graph(spec) == graph
    other = build_run_graph(dataclasses.replace(spec, root_seed=1))
    assert other.runs["elder.r0.e00"].teacher_seed != graph.runs["elder.r0.e00"].teacher_seed


def test_the_walker_classroom_presets_are_costed_by_the_dry_run(capsys):
    from orchestration.cli import main

    for body in ("default", "short"):
        command = ["run", "--preset", f"classroom-walker-{body}", "--dry-run", "--no-calibrate"]
        assert main(command) == 0
        captured = capsys.readouterr()
        assert f"'classroom-walker-{body}': walker-{body}" in captured.err
        assert "the paper's code: 2,040 CPU-hours" in captured.err
        assert "plus 34,200 assessment episodes" in captured.err
        assert "elder.short.e07:elder: to 10000000 env steps" in captured.out
        assert "classroom-again-mm.s29:classroom: to 10000000 env steps after" in captured.out


def test_uncalibrated_the_estimate_uses_our_speed_in_the_precision_this_machine_picks(
    monkeypatch,
):
    from orchestration.cli_run import OUR_STEPS_MEASURED_ON, OUR_STEPS_PER_CPU_S, cost_estimate
    from student_worker import hardware

    steps = 20_000_000
    for flags, precision in (({"avx2"}, "fp32"), ({"avx512_bf16"}, "bf16")):
        monkeypatch.setattr(hardware, "cpu_flags", lambda flags=flags: frozenset(flags))
        line = cost_estimate(steps, 1.0, {})
        hours = steps / OUR_STEPS_PER_CPU_S[precision] / 3600
        assert f"{hours:,.0f} CPU-hours for our SAC in {precision}" in line
        assert "the paper's code: 30 CPU-hours" in line
        assert f"measured on {OUR_STEPS_MEASURED_ON}, not on this machine" in line
    # An explicit precision wins over the machine's.
    assert "in fp32" in cost_estimate(steps, 1.0, {"precision": "fp32"})

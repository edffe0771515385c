"""The parity benchmark's machinery on tiny budgets: curves, report, and exact resume."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from benchmarks import sac_learning_parity as parity


def _spec(tmp_path, name: str, variant: str = "ours-fp32") -> parity.RunSpec:
    stage = parity.smoke(parity.STAGES["walker"])
    return parity.RunSpec(stage, variant, 0, str(tmp_path / name), str(tmp_path / f"{name}.st"))


def interrupt_at_third_evaluation(tmp_path, name: str, monkeypatch) -> None:
    """Run ``name`` and interrupt it at its third evaluation (after one checkpoint)."""
    calls = {"n": 0}
    real_evaluate = parity.evaluate

    def evaluate_then_crash(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(parity, "evaluate", evaluate_then_crash)
    with pytest.raises(KeyboardInterrupt):
        parity.run(_spec(tmp_path, name))
    monkeypatch.setattr(parity, "evaluate", real_evaluate)


def test_ours_resumed_after_an_interruption_equals_an_uninterrupted_run(tmp_path, monkeypatch):
    whole = parity.run(_spec(tmp_path, "whole"))
    assert whole["done"] and len(whole["evals"]) == 3  # steps 0, 300, 600

    interrupt_at_third_evaluation(tmp_path, "cut", monkeypatch)
    cut = json.loads((tmp_path / "cut/runs/walker.ours-fp32.s0.json").read_text())
    assert not cut["done"] and len(cut["evals"]) == 2

    resumed = parity.run(_spec(tmp_path, "cut"))
    assert resumed["done"] and resumed["resumes"] == 1
    assert resumed["evals"] == whole["evals"]
    assert resumed["episodes"] == whole["episodes"]
    # A finished run is not trained again, and its checkpoint (the buffer) is gone.
    assert parity.run(_spec(tmp_path, "cut"))["resumes"] == 1
    assert not (tmp_path / "cut.st" / "walker.ours-fp32.s0").exists()


def test_report_tables_every_checkpoint_and_draws_the_curves(tmp_path):
    stage = replace(parity.smoke(parity.STAGES["pendulum"]), variants=("ours-fp32",))
    parity.run(parity.RunSpec(stage, "ours-fp32", 0, str(tmp_path), str(tmp_path / "st")))
    text = parity.report(tmp_path, [stage])
    assert "| steps | ours-fp32 |" in text
    assert "| 300 | " in text and "| 600 | " in text
    assert "AMD" in text or "Intel" in text or "(" in text  # the hardware line
    assert (tmp_path / "pendulum.png").stat().st_size > 0
    assert (tmp_path / "summary.md").read_text() == text


def test_sb3_reference_runs_and_resumes(tmp_path):
    pytest.importorskip("stable_baselines3")
    spec = _spec(tmp_path, "sb3", variant="sb3")
    result = parity.run(spec)
    assert result["done"] and result["evals"][0][0] == 0
    assert result["evals"][-1][0] >= spec.stage.steps


def test_a_run_locked_by_another_process_is_skipped_not_trained_twice(tmp_path):
    import fcntl

    spec = _spec(tmp_path, "shared")
    (tmp_path / "shared.st").mkdir()
    with open(tmp_path / "shared.st" / f"{spec.key}.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a running benchmark holds
        skipped = parity.run(spec)
        assert not skipped["done"] and not skipped["evals"]
        assert not (tmp_path / "shared.st" / spec.key).exists()  # no checkpoint written
    assert parity.run(spec)["done"]  # once the lock is free, the run trains


def test_runs_patterns_select_the_runs_of_the_plan():
    args = parity.argparse.Namespace(
        stages="pendulum,walker",
        smoke=False,
        device="cpu",
        force_bf16=False,
        no_sb3=False,
        out="o",
        state="s",
        runs="walker.*.s1,pendulum.sb3.s0",
    )
    _, specs = parity.plan(args)
    keys = {s.key for s in specs}
    assert "pendulum.sb3.s0" in keys and "walker.sb3.s1" in keys and "walker.ours-fp32.s1" in keys
    assert not any(k.startswith("walker.") and k.endswith(".s0") for k in keys)
    assert "pendulum.ours-fp32.s0" not in keys


def test_stumps_envs_carry_their_body_and_the_flat_task_for_both_libraries():
    """SB3 resets its env without options, so the stage's task is set on the env itself."""
    stage = parity.STAGES["stumps"]
    assert parity.is_sb3("sb3-short") and not parity.is_sb3("ours-fp32-short")
    for variant, body in (("sb3-short", "short"), ("ours-fp32-default", "default")):
        env = parity.make_env(stage, variant).unwrapped
        env.reset(seed=0)
        assert env.walker_name == body
        assert (env.stump_height, env.stump_spacing) == (0.0, 6.0)


def test_a_resume_without_its_results_file_does_not_score_the_resumed_policy_as_step_0(
    tmp_path, monkeypatch
):
    interrupt_at_third_evaluation(tmp_path, "cut", monkeypatch)
    (tmp_path / "cut/runs/walker.ours-fp32.s0.json").unlink()  # lost; the checkpoint is kept

    resumed = parity.run(_spec(tmp_path, "cut"))
    assert resumed["done"]
    assert resumed["evaluations_lost_before"] > 300  # the checkpoint after the 300 evaluation
    assert [steps for steps, _ in resumed["evals"]] == [600]

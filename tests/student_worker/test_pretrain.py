"""Pretrained walkers: made by student_worker.pretrain, the start of every demo run."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from student_worker.learners import LearnerSpec, WalkerLearner
from student_worker.pretrain import PRETRAIN_SAC, pretrain, resolve_pretrained

TINY_PRETRAIN = dataclasses.replace(
    PRETRAIN_SAC,
    hidden_sizes=(16, 16),
    batch_size=32,
    buffer_size=2_000,
    random_steps=100,
    update_after=100,
    train_freq=8,
    gradient_steps=8,
)
SAC = {"hidden_sizes": [16, 16], "batch_size": 32, "buffer_size": 2_000, "auto_entropy": True}


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    out = tmp_path_factory.mktemp("pretrained") / "walker-default-flat"
    record = pretrain("default", 400, 0, out, config=TINY_PRETRAIN, eval_every=200,
                      eval_episodes=1, log=lambda _: None)  # fmt: skip
    return out, record


def test_pretraining_writes_the_networks_and_its_record(pretrained):
    out, record = pretrained
    assert (out / "agent.pt").is_file() and not (out / "buffer.npz").exists()
    saved = json.loads((out / "pretrain.json").read_text())
    assert saved == json.loads(json.dumps(record))
    assert [e[0] for e in saved["evals"]] == [0, 200, 400]
    assert saved["walker"] == "default" and saved["sac"]["hidden_sizes"] == [16, 16]
    assert resolve_pretrained(str(out)) == (out, "default")


def test_a_walker_learner_starts_from_the_pretrained_networks(pretrained):
    out, record = pretrained
    learner = WalkerLearner(LearnerSpec("walker-default", seed=3, sac=SAC, pretrained=str(out)))
    saved = torch.load(out / "agent.pt", weights_only=True)
    for name, value in saved["actor"].items():
        assert torch.equal(learner.agent.actor.state_dict()[name], value)
    # Already a walker: no random warm-up, and the learned alpha carries over.
    assert learner.agent.config.random_steps == 0
    assert learner.agent.alpha == pytest.approx(record["final_alpha"])
    fresh = WalkerLearner(LearnerSpec("walker-default", seed=3, sac=SAC))
    assert not torch.equal(fresh.agent.actor.weights[0], learner.agent.actor.weights[0])


@pytest.mark.parametrize(
    ("spec", "error", "message"),
    [
        (LearnerSpec("walker-short", 0, sac=SAC), ValueError, "trained with the default body"),
        (LearnerSpec("walker-default", 0, sac={}), ValueError, r"\(16, 16\).*\(400, 300\)"),
    ],
)
def test_a_mismatched_pretrained_walker_is_refused(pretrained, spec, error, message):
    with pytest.raises(error, match=message):
        WalkerLearner(dataclasses.replace(spec, pretrained=str(pretrained[0])))


def test_an_unknown_pretrained_walker_names_the_shipped_ones():
    with pytest.raises(FileNotFoundError, match=r"no-such-walker.*shipped"):
        resolve_pretrained("no-such-walker")

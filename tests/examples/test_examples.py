"""The examples under examples/ run at CI size against a real ``classroom serve`` (SQLite).

Each runs as a user would run it (a script, its own process) with tiny step counts, and
the test checks what the example claims: the teacher applied exactly the episodes the
trainer ran, and the curriculum could be read and watched while it trained.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.teacher_service.test_service_restart import ROOT, Serve


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Serve]:
    server = Serve(tmp_path_factory.mktemp("service") / "classroom.db")
    yield server
    code, out = server.terminate()
    assert code == 0, out


def example(name: str, *args: str, timeout: float = 300) -> str:
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


@pytest.fixture(scope="module")
def sb3_counts(service: Serve, tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    """One run of the SB3 example (300 steps, episodes of 40): what SB3 and the teacher say."""
    out = tmp_path_factory.mktemp("sb3") / "counts.json"
    small = ("--steps", "300", "--max-episode-steps", "40", "--learning-starts", "100")
    example("sb3_stump_tracks.py", "--address", service.address, *small, "--json", str(out))
    return json.loads(out.read_text())


def test_sb3_sac_episodes_equal_the_teachers(sb3_counts: dict[str, int]) -> None:
    assert sb3_counts["sb3_episodes"] == sb3_counts["teacher_episodes"] == 300 // 40


def test_the_curriculum_can_be_read_after_training(
    service: Serve, sb3_counts: dict[str, int]
) -> None:
    """``client.curriculum`` now, then the watch until its deadline (1 s: nothing changes)."""
    text = example(
        "watch_curriculum.py",
        "--address",
        service.address,
        "--student",
        "sb3-sac",
        "--timeout",
        "1",
    )
    episodes = sb3_counts["teacher_episodes"]
    assert text.startswith(f"version 0: alp-gmm, {episodes} episodes, 0 fits"), text
    assert "recent mean return" in text and len(text.splitlines()) == 1


@pytest.mark.parametrize(
    "mode",
    [("--student-each", "--async"), (), ("--batch",)],
    ids=["async-a-student-each", "sync-shared", "sync-batched"],
)
def test_a_vector_env_loop_counts_every_episode_once(
    service: Serve, tmp_path: Path, mode: tuple[str, ...]
) -> None:
    out = tmp_path / "counts.json"
    student = {(): "vector-shared", ("--batch",): "vector-batched"}.get(mode, "vector-each")
    example(
        "vector_env_loop.py",
        *("--address", service.address, "--student", student, "--num-envs", "2"),
        *("--steps", "720", "--max-episode-steps", "30", "--fit-rate", "10", "--json", str(out)),
        *mode,
    )
    counts = json.loads(out.read_text())
    # 360 steps per sub-env, an episode every 31 (30 steps and the autoreset step): at
    # least 10 for the first student, its first ALP-GMM fit.
    assert counts["loop_episodes"] == counts["teacher_episodes"] >= 2 * 11
    # The watcher saw the first student's curriculum change while the loop ran.
    assert counts["versions"][0] == 0 and counts["versions"][-1] >= 1
    if mode == ("--batch",):  # both sub-envs end together (same TimeLimit): one message
        assert counts["messages"] * 2 == counts["teacher_episodes"]


def test_sb3_sac_answers_a_self_paced_teacher_with_its_critics(
    service: Serve, tmp_path: Path
) -> None:
    """The SB3 example with ``--algorithm self-paced``: an update every 80 steps, each
    valued by SB3's critics through the wrapper's ``value_fn``."""
    out = tmp_path / "counts.json"
    small = ("--steps", "300", "--max-episode-steps", "40", "--learning-starts", "100")
    hyper = json.dumps({"sp_update_frequency": 80, "sp_update_offset": 80})
    example(
        "sb3_stump_tracks.py",
        *("--address", service.address, "--student", "sb3-self-paced"),
        *("--algorithm", "self-paced", "--hyperparameters", hyper),
        *small,
        *("--json", str(out)),
    )
    counts = json.loads(out.read_text())
    assert counts["sb3_episodes"] == counts["teacher_episodes"] == 300 // 40
    # Steps 80, 160 and 240 are passed by episodes that end at 80, 160 and 240.
    assert counts["value_requests"] == 3


# TeachMyAgent's teachers through the same example: its main() in this process, one
# after the other (a process each would import torch and SB3 five more times).
TEACHMYAGENT_SMALL = {
    "adr": {},
    "covar-gmm": {"fit_rate": 3, "max_components": 3},
    "riac": {"max_region_size": 4},
    "goal-gan": {"gg_update_size": 2, "gan_pretrain_iters": 10, "gan_train_iters": 10},
    "setter-solver": {"ss_update_frequency": 2, "setter_hidden_size": 8},
}
"""Each teacher's settings scaled to a run of five episodes (a fit, a split, a training
round can happen within it)."""


@pytest.mark.parametrize("algorithm", sorted(TEACHMYAGENT_SMALL))
def test_sb3_sac_trains_on_every_teachmyagent_teacher(
    service: Serve, algorithm: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.syspath_prepend(str(ROOT / "examples"))  # as the script: _common beside it
    import sb3_stump_tracks

    hyper = json.dumps(TEACHMYAGENT_SMALL[algorithm])
    counts = sb3_stump_tracks.main(
        [
            *("--address", service.address, "--student", f"sb3-{algorithm}"),
            *("--algorithm", algorithm, "--hyperparameters", hyper),
            *("--steps", "200", "--max-episode-steps", "40", "--learning-starts", "150"),
        ]
    )
    assert counts["sb3_episodes"] == counts["teacher_episodes"] == 200 // 40

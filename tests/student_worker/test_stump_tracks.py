"""Stump Tracks env (the reference, "Stump Tracks"): API, task, terrain, bodies, copies."""

from __future__ import annotations

import copy
import math
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d import bipedal_walker as stock
from gymnasium.envs.box2d.bipedal_walker import BipedalWalker, BipedalWalkerHeuristics
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

import student_worker.envs as envs
from student_worker.envs import StumpTracks

STEP = 14 / 30  # one terrain step, world units


def _random_actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 4)).astype(np.float32)


def _rollout(env: gym.Env, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    observations, rewards = [], []
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.array(observations), np.array(rewards)


def _heuristic_episode(env: StumpTracks, seed: int) -> tuple[float, float]:
    """Return and final hull x of Gymnasium's hand-written walking controller."""
    obs, _ = env.reset(seed=seed)
    controller = BipedalWalkerHeuristics()
    total = 0.0
    for _ in range(2000):
        obs, reward, terminated, _, _ = env.step(controller.step_heuristic(obs))
        total += reward
        if terminated:
            break
    return total, env.hull.position.x


# ------------------------------------------------------------------ registration / API


@pytest.mark.parametrize("walker", ["default", "short"])
def test_make_registers_env_with_2000_step_limit(walker: str) -> None:
    env = gym.make("StumpTracks-v0", walker=walker)
    assert env.spec is not None and env.spec.max_episode_steps == 2000
    obs, info = env.reset(seed=0, options={"stump_height": 1.0, "stump_spacing": 2.0})
    assert obs.shape == (24,) and obs.dtype == np.float32
    assert env.action_space.shape == (4,)
    assert info == {"stump_height": 1.0, "stump_spacing": 2.0}
    assert env.unwrapped.walker_name == walker


def test_unknown_walker_is_rejected() -> None:
    with pytest.raises(ValueError, match="walker must be one of"):
        StumpTracks(walker="tall")


@pytest.mark.parametrize(
    ("height", "spacing", "bad"),
    [
        (-0.01, 1.0, "stump_height"),
        (3.01, 1.0, "stump_height"),
        (math.nan, 1.0, "stump_height"),
        (math.inf, 1.0, "stump_height"),
        (1.0, -1.0, "stump_spacing"),
        (1.0, 6.5, "stump_spacing"),
        (1.0, math.nan, "stump_spacing"),
    ],
)
def test_out_of_range_task_raises_naming_parameter_and_range(
    height: float, spacing: float, bad: str
) -> None:
    bounds = r"\[0\.0, 3\.0\]" if bad == "stump_height" else r"\[0\.0, 6\.0\]"
    pattern = f"{bad}.*{bounds}"
    env = StumpTracks()
    with pytest.raises(ValueError, match=pattern):
        env.set_task(height, spacing)
    with pytest.raises(ValueError, match=pattern):
        env.reset(options={"stump_height": height, "stump_spacing": spacing})
    with pytest.raises(ValueError, match=pattern):
        StumpTracks(stump_height=height, stump_spacing=spacing)
    assert env.task == envs.DEFAULT_TASK  # a rejected task leaves the old one in place


def test_box_edges_are_valid_tasks() -> None:
    env = StumpTracks()
    for task in [(0.0, 0.0), (3.0, 6.0), (0.0, 6.0), (3.0, 0.0)]:
        env.reset(seed=0, options={"stump_height": task[0], "stump_spacing": task[1]})
        assert env.task == task


def test_unknown_reset_option_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown reset option"):
        StumpTracks().reset(options={"stump_heigth": 1.0})


def test_task_persists_across_resets_until_changed() -> None:
    env = gym.make("StumpTracks-v0")
    env.reset(seed=0, options={"stump_height": 2.0, "stump_spacing": 1.0})
    _, info = env.reset()
    assert info == {"stump_height": 2.0, "stump_spacing": 1.0}
    env.reset(options={"stump_spacing": 4.0})  # one key: the other is kept
    assert env.unwrapped.task == (2.0, 4.0)
    env.unwrapped.set_task(0.5, 0.5)
    _, info = env.reset()
    assert info == {"stump_height": 0.5, "stump_spacing": 0.5}


# ------------------------------------------------------------------------------ terrain


@pytest.mark.parametrize(("height", "spacing"), [(1.5, 0.5), (0.0, 6.0), (3.0, 0.0)])
def test_track_layout_follows_the_task(height: float, spacing: float) -> None:
    env = StumpTracks(stump_height=height, stump_spacing=spacing)
    env.reset(seed=3)
    x, h = env.stump_x, env.stump_heights
    assert x[0] == pytest.approx(20 * STEP)  # flat start pad of 20 terrain steps
    np.testing.assert_allclose(np.diff(x), STEP + max(0.01, spacing))  # stump + flat gap
    assert x[-1] + STEP <= 199 * STEP + 1e-9  # no stump overhangs the track
    assert h.min() >= 0.05 * STEP - 1e-12
    if height > 0.5:  # N(mu_h, 0.1) terrain steps, not clipped
        assert np.mean(h) / STEP == pytest.approx(height, abs=0.1)
        assert np.std(h) / STEP == pytest.approx(0.1, abs=0.05)
    assert set(env.terrain_y) == {env.track_spec.terrain_height}  # flat ground
    assert len(env.terrain_x) == 200


_ONE_ENV = StumpTracks()


@settings(max_examples=40, deadline=None)
@given(
    height=st.floats(0.0, 3.0),
    spacing=st.floats(0.0, 6.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_any_task_in_the_box_builds_a_valid_track(height: float, spacing: float, seed: int) -> None:
    obs, info = _ONE_ENV.reset(
        seed=seed, options={"stump_height": height, "stump_spacing": spacing}
    )
    assert obs in _ONE_ENV.observation_space
    assert info == {"stump_height": height, "stump_spacing": spacing}
    x = _ONE_ENV.stump_x
    assert len(x) >= 1 and x[-1] + STEP <= _ONE_ENV.track_spec.end_x + 1e-9
    assert np.all(np.diff(x) >= STEP + 0.01 - 1e-9)
    assert np.all(_ONE_ENV.stump_heights >= 0.05 * STEP - 1e-12)


@given(
    height=st.one_of(st.floats(max_value=-1e-9), st.floats(min_value=3.0 + 1e-9), st.just(math.nan))
)
def test_any_height_outside_the_box_is_rejected(height: float) -> None:
    with pytest.raises(ValueError, match="stump_height"):
        _ONE_ENV.set_task(height, 1.0)


def test_same_seed_and_task_give_the_same_track_and_episode() -> None:
    task = {"stump_height": 1.2, "stump_spacing": 1.5}
    a, b = StumpTracks(), StumpTracks()
    obs_a, _ = a.reset(seed=7, options=task)
    obs_b, _ = b.reset(seed=7, options=task)
    np.testing.assert_array_equal(a.stump_heights, b.stump_heights)
    np.testing.assert_array_equal(obs_a, obs_b)
    actions = _random_actions(150)
    for x, y in zip(_rollout(a, actions), _rollout(b, actions), strict=True):
        np.testing.assert_array_equal(x, y)
    b.reset(seed=8, options=task)
    assert not np.array_equal(a.stump_heights, b.stump_heights)


def test_terrain_ignores_the_global_numpy_rng() -> None:
    env = StumpTracks(stump_height=1.0, stump_spacing=1.0)
    np.random.seed(0)  # noqa: NPY002  (the legacy global RNG is the point)
    env.reset(seed=1)
    first = env.stump_heights.copy()
    np.random.seed(12345)  # noqa: NPY002
    env.reset(seed=1)
    np.testing.assert_array_equal(first, env.stump_heights)


def test_episode_does_not_depend_on_earlier_episodes() -> None:
    used = StumpTracks()
    for seed, spacing in [(1, 0.2), (2, 5.0), (3, 3.0)]:
        used.reset(seed=seed, options={"stump_height": 2.5, "stump_spacing": spacing})
        _rollout(used, _random_actions(60, seed))
    task = {"stump_height": 1.0, "stump_spacing": 2.0}
    used.reset(seed=11, options=task)
    fresh = StumpTracks()
    fresh.reset(seed=11, options=task)
    actions = _random_actions(200, seed=5)
    for x, y in zip(_rollout(used, actions), _rollout(fresh, actions), strict=True):
        np.testing.assert_array_equal(x, y)


def test_lidar_sees_stumps() -> None:
    # At the start the most forward rays reach past the first stump, 4.7 units ahead and
    # 1.2 units below the hull: only a tall stump there can cut them short.
    low, tall = StumpTracks(), StumpTracks()
    obs_low, _ = low.reset(seed=0, options={"stump_height": 0.0, "stump_spacing": 6.0})
    obs_tall, _ = tall.reset(seed=0, options={"stump_height": 3.0, "stump_spacing": 6.0})
    assert obs_low[-1] == 1.0
    assert obs_tall[-1] < 1.0


def test_heuristic_walker_masters_easy_track_and_is_stopped_by_tall_stumps() -> None:
    env = StumpTracks(stump_height=0.0, stump_spacing=6.0)
    total, x = _heuristic_episode(env, seed=0)
    assert x > env.track_spec.finish_x and total > 230  # success past terrain step 190
    env.set_task(3.0, 0.5)
    total, x = _heuristic_episode(env, seed=0)
    assert x < env.stump_x[0] + STEP and total < 0  # no further than the first stump


# ------------------------------------------------------------------- Gymnasium parity


def test_step_matches_gymnasium_bipedal_walker_step() -> None:
    # Twin envs on the same track: ours stepped by StumpTracks.step, the other by the stock
    # BipedalWalker.step (which reads the same instance's bodies and world).
    ours, theirs = StumpTracks(), StumpTracks()
    task = {"stump_height": 1.0, "stump_spacing": 1.0}
    ours.reset(seed=3, options=task)
    theirs.reset(seed=3, options=task)
    for t, a in enumerate(_random_actions(400)):
        obs, reward, terminated, _, _ = ours.step(a)
        obs_ref, reward_ref, terminated_ref, _, _ = BipedalWalker.step(theirs, a)
        np.testing.assert_array_equal(obs, obs_ref, err_msg=f"step {t}")
        # Gymnasium sums the torque cost in float32 for float32 actions; we use float64.
        assert reward == pytest.approx(float(reward_ref), abs=1e-5)
        assert terminated == terminated_ref
        if terminated:
            break


def test_hull_contact_ends_episode_with_minus_100() -> None:
    # With zero torque the short walker's knees give way and its hull hits the ground.
    env = StumpTracks(walker="short")
    env.reset(seed=0)
    for _ in range(300):
        _, reward, terminated, _, _ = env.step(np.zeros(4, dtype=np.float32))
        if terminated:
            break
    assert terminated and reward == -100.0


def test_step_before_reset_raises() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        StumpTracks().step(np.zeros(4, dtype=np.float32))


def test_passes_gymnasium_env_checker(monkeypatch: pytest.MonkeyPatch) -> None:
    # check_env also opens the "human" render mode: keep pygame off any real display.
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    for walker in ("default", "short"):
        env = gym.make("StumpTracks-v0", walker=walker)
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)  # gymnasium's checker warnings
            check_env(env.unwrapped)


# ---------------------------------------------------------------------------- bodies


def _leg_half_extents(env: StumpTracks) -> tuple[float, float]:
    vertices = np.array(env.legs[0].fixtures[0].shape.vertices)
    return float(vertices[:, 0].max()), float(vertices[:, 1].max())


def test_default_and_short_walkers_live_in_one_process() -> None:
    default, short = StumpTracks(walker="default"), StumpTracks(walker="short")
    default.reset(seed=0)
    short.reset(seed=0)
    assert _leg_half_extents(default) == pytest.approx((4 / 30, 17 / 30))
    assert _leg_half_extents(short) == pytest.approx((4 / 30, 8.5 / 30))
    ground = default.track_spec.terrain_height
    foot_down = {"default": 0, "short": 0}
    for a in _random_actions(40) * 0.3:  # interleaved, gentle random torques
        for name, env in (("default", default), ("short", short)):
            obs, _, terminated, _, _ = env.step(a)
            assert not terminated
            foot_down[name] += int(obs[8] or obs[13])  # the walker stays on its feet
            hull_bottom = env.hull.position.y + env.walker_spec.leg_down
            assert hull_bottom > ground
    assert foot_down["default"] > 25 and foot_down["short"] > 25
    assert short.hull.position.y < default.hull.position.y - 0.5  # shorter legs, lower hull
    # Neither build touched Gymnasium's module constants.
    assert stock.LEG_H == 34 / 30 and stock.TERRAIN_LENGTH == 200


@pytest.mark.parametrize("walker", ["default", "short"])
def test_walker_starts_standing_on_the_ground(walker: str) -> None:
    env = StumpTracks(walker=walker)
    obs, _ = env.reset(seed=0)
    assert obs[8] == 1.0 and obs[13] == 1.0  # both feet touch the ground after the first step
    ground = env.track_spec.terrain_height
    for _ in range(20):
        env.step(np.zeros(4, dtype=np.float32))
        feet = [env.legs[i] for i in (1, 3)]
        lowest = min(
            v[1] for f in feet for v in (f.transform * p for p in f.fixtures[0].shape.vertices)
        )
        assert lowest == pytest.approx(ground, abs=0.05)  # resting on, not in, the ground
        assert env.hull.position.y + env.walker_spec.leg_down > ground + env.walker_spec.leg_h


# --------------------------------------------------------------------------- copying


def test_pickle_and_deepcopy_keep_configuration_task_and_rng() -> None:
    env = gym.make("StumpTracks-v0", walker="short")
    env.reset(seed=5, options={"stump_height": 2.2, "stump_spacing": 0.7})
    _rollout(env, _random_actions(10))
    rng_state = copy.deepcopy(env.unwrapped.np_random.bit_generator.state)
    for clone in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        assert clone.unwrapped.walker_name == "short"
        assert clone.unwrapped.task == (2.2, 0.7)
        assert clone.spec is not None and clone.spec.id == "StumpTracks-v0"
        assert clone.unwrapped.walker_spec.leg_h == pytest.approx(17 / 30)
        # The generator travels with it: the next unseeded reset draws the same track.
        env.unwrapped.np_random.bit_generator.state = copy.deepcopy(rng_state)
        obs, _ = env.reset()
        clone_obs, _ = clone.reset()
        np.testing.assert_array_equal(clone.unwrapped.stump_heights, env.unwrapped.stump_heights)
        np.testing.assert_array_equal(clone_obs, obs)
    raw = StumpTracks(walker="default", stump_height=1.0, stump_spacing=2.0)
    restored = pickle.loads(pickle.dumps(raw))  # never reset: no generator yet
    assert restored.task == (1.0, 2.0) and restored.walker_name == "default"
    restored.reset(seed=0)


# -------------------------------------------------------------------------- rendering


def test_rgb_array_render_and_png_helper(tmp_path) -> None:
    env = gym.make("StumpTracks-v0", render_mode="rgb_array")
    env.reset(seed=0, options={"stump_height": 2.0, "stump_spacing": 1.0})
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    path = envs.render_track_png(tmp_path / "track.png", stump_height=2.0, stump_spacing=1.0)
    with Image.open(path) as image:
        assert image.format == "PNG"
        decoded = np.asarray(image.convert("RGB"))
    assert decoded.shape == (400, 600, 3)
    assert len(np.unique(decoded.reshape(-1, 3), axis=0)) > 5  # sky, ground, stumps, walker


def test_gif_helper_writes_several_frames(tmp_path) -> None:
    path = envs.render_episode_gif(
        tmp_path / "episode.gif",
        stump_height=1.0,
        stump_spacing=2.0,
        walker="short",
        max_steps=12,
        frame_every=4,
    )
    with Image.open(path) as image:
        assert image.format == "GIF" and image.size == (600, 400)
        assert image.n_frames == 4  # the reset frame, then steps 4, 8 and 12


# -------------------------------------------------------------------------- benchmark


def test_speed_benchmark_runs_and_prints_a_ratio_table(capsys: pytest.CaptureFixture[str]) -> None:
    # Smoke test only (tiny run); the numbers come from `python benchmarks/walker_env_speed.py`.
    from benchmarks import walker_env_speed

    assert walker_env_speed.main(["--rounds", "1", "--steps", "30"]) == 0
    table = capsys.readouterr().out
    assert "BipedalWalker-v3" in table and "1.00x" in table
    assert table.count("StumpTracks-v0") == 6  # 2 walkers x 3 tasks

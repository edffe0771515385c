"""ALP-GMM (AGAIN appendix A, Alg. 1) on the toy student."""

import json
from pathlib import Path

import numpy as np
import pytest

from student_worker.toy import ToyStudent
from teacher_service.teachers import ALPGMMTeacher, decode_state, encode_state, make_teacher
from teacher_service.teachers.gaussians import ALPMixture
from tests.cross_cpu import other_cpus, run_python
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS, drive


def new_teacher(seed=1, **kwargs) -> ALPGMMTeacher:
    teacher = make_teacher("alp-gmm", LOW, HIGH, seed, TOY_REWARDS, **kwargs)
    assert isinstance(teacher, ALPGMMTeacher)
    return teacher


def test_bootstrap_is_uniform_then_fits_every_fit_rate():
    teacher = new_teacher(fit_rate=100)
    student = ToyStudent(LOW, HIGH, seed=0)
    drive(teacher, student, 99)
    assert teacher.fit_count == 0
    assert teacher.curriculum_state().random_ratio == 1.0
    drive(teacher, student, 1)
    assert teacher.fit_count == 1
    drive(teacher, student, 250)
    assert teacher.fit_count == 3
    assert [episode for episode, _ in teacher.fits] == [100, 200, 300]
    state = teacher.curriculum_state()
    assert state.random_ratio == 0.1
    assert 2 <= len(state.gaussians) <= 10
    assert pytest.approx(sum(g.weight for g in state.gaussians)) == 1.0
    assert all(len(g.mean) == 2 and len(g.covariance) == 2 for g in state.gaussians)


@pytest.mark.parametrize("backend", ["numpy", "sklearn"])
def test_fit_keeps_the_lowest_aic_mixture_of_the_reference(backend):
    """The reference's refit: GaussianMixture(k, random_state=<the teacher's seed>) for
    k = 2..10, lowest AIC kept; both backends give that mixture."""
    from sklearn.mixture import GaussianMixture

    teacher = new_teacher(seed=42, fit_rate=200, gmm_backend=backend)
    rng = np.random.default_rng(5)
    # Three separated clusters with distinct progress: AIC should not pick one blob.
    centres = [(0.5, 1.0), (2.5, 5.0), (1.5, 3.0)]
    for i in range(200):
        task = np.clip(rng.normal(centres[i % 3], 0.05), LOW, HIGH)
        teacher.update(task, float(i % 3) / 2)
    window = np.column_stack([teacher.history.tasks, teacher.history.alps])
    gmms = [
        GaussianMixture(k, covariance_type="full", random_state=42).fit(window)
        for k in range(2, 11)
    ]
    best = min(gmms, key=lambda g: g.aic(window))
    kept = teacher.mixture
    assert kept is not None
    assert kept.size == best.n_components >= 3
    np.testing.assert_allclose(kept.means, best.means_, rtol=1e-6, atol=1e-8)


class _Recorder:
    """A fitter that runs each job here and keeps it."""

    def __init__(self) -> None:
        self.jobs: list = []

    def __call__(self, job):
        self.jobs.append(job)
        return job.run()


@pytest.mark.parametrize("seed", [7, 2**40 + 7])
def test_every_refit_is_seeded_with_the_teachers_seed(seed):
    """As in the reference, whose mixtures are built once with random_state = the seed:
    every refit starts from the same stream, and fitting draws nothing from the stream
    that samples tasks. (The earlier release drew a fresh seed per refit from it.)"""
    teacher = new_teacher(seed=seed)
    recorder = _Recorder()
    teacher.use_fitter(recorder)
    student = ToyStudent(LOW, HIGH, seed=0)
    drive(teacher, student, 749)
    task = teacher.sample_task()
    rng_before = teacher._rng.bit_generator.state
    teacher.update(task, student.episode(task))  # the third refit
    assert teacher._rng.bit_generator.state == rng_before  # it drew nothing
    assert len(recorder.jobs) == 3
    assert {job.seed for job in recorder.jobs} == {seed % 2**32} == {teacher.fit_seed}
    assert not any(job.legacy for job in recorder.jobs)


def test_fit_seed_is_part_of_the_state_and_checked():
    teacher = new_teacher(seed=3)
    drive(teacher, ToyStudent(LOW, HIGH, seed=0), 260)
    state = teacher.state_dict()
    assert state["teacher"]["fit_seed"] == 3
    other = new_teacher(seed=3)
    state["teacher"]["fit_seed"] = 99
    other.load_state_dict(state)
    assert other.fit_seed == 99
    before = encode_state(other.state_dict())
    for bad in (-1, 2**32, 1.5, True, "3"):
        state["teacher"]["fit_seed"] = bad
        with pytest.raises(ValueError, match="fit_seed"):
            other.load_state_dict(state)
        assert other.fit_seed == 99 and encode_state(other.state_dict()) == before


LEGACY_DATA = Path(__file__).parent / "data"


def continue_legacy_state(backend: str) -> dict[str, np.ndarray]:
    """Restore the earlier release's saved ALP-GMM (``legacy_alp_gmm_<backend>.npz``) and
    feed it the file's returns; what it proposes, how often it refitted, where it ends.

    The file was written by the release before per-teacher fit seeds (commit cf7e069): an
    ALP-GMM (seed 5, toy student seed 2) saved after 510 episodes, and the 520 tasks it
    proposed next (two refits) with their returns. Its state has no fit_seed: restored
    today, the teacher draws a seed per refit from its RNG and runs the numpy backend's
    earlier arithmetic.
    """
    data = np.load(LEGACY_DATA / f"legacy_alp_gmm_{backend}.npz")
    state = decode_state(data["state"].tobytes())
    assert "fit_seed" not in state["teacher"]
    teacher = new_teacher(seed=5, gmm_backend=backend)
    recorder = _Recorder()
    teacher.use_fitter(recorder)
    teacher.load_state_dict(state)
    assert teacher.fit_seed is None
    proposed = []
    for reward in data["rewards"]:
        proposed.append(teacher.sample_task())
        teacher.update(proposed[-1], float(reward))
    assert all(job.legacy for job in recorder.jobs)
    # It stays a legacy teacher across its own state round-trips.
    assert "fit_seed" not in teacher.state_dict()["teacher"]
    return {
        "tasks": np.array(proposed),
        "final_means": teacher.mixture.means,
        "fits": np.array([teacher.fit_count, len(recorder.jobs)]),
    }


def assert_continues_the_legacy_run(got: dict[str, np.ndarray], backend: str) -> None:
    """The promise across CPUs (docs/durability.md, "Across CPUs"): the same number of
    proposals and refits, and the same tasks and mixture up to the last bits that BLAS
    and numpy's SIMD kernels leave to the CPU (this fixture's run never lets them grow)."""
    data = np.load(LEGACY_DATA / f"legacy_alp_gmm_{backend}.npz")
    assert got["tasks"].shape == data["tasks"].shape
    assert got["fits"].tolist() == [4, 2]
    space = new_teacher().space
    for step, (proposed, task) in enumerate(zip(got["tasks"], data["tasks"], strict=True)):
        assert space.same_task_up_to_rounding(proposed, task), (step, proposed, task)
    np.testing.assert_allclose(got["final_means"], data["final_means"], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("backend", ["numpy", "sklearn"])
def test_a_state_from_the_earlier_release_continues(backend):
    """The fixture was written on an AVX2 machine; on this one it continues the same run
    (bit for bit only where this machine computes as that one did)."""
    assert_continues_the_legacy_run(continue_legacy_state(backend), backend)


@pytest.mark.parametrize("cpu", sorted(other_cpus()) or ["none"])
def test_the_earlier_release_continues_on_other_cpus(cpu, tmp_path):
    """Under another CPU's BLAS kernels and numpy loops (tests/cross_cpu.py) both
    backends keep the promise, and the tasks do differ from the fixture in their last
    bits under at least one backend: the promise is up to rounding, not bit for bit."""
    if cpu == "none":
        pytest.skip("no other CPU's arithmetic to try on this machine (x86-64 Linux only)")
    out = tmp_path / "continued.npz"
    run_python(
        "import numpy as np\n"
        "from tests.teacher_service.test_alp_gmm import continue_legacy_state\n"
        "got = {b: continue_legacy_state(b) for b in ('numpy', 'sklearn')}\n"
        f"np.savez({str(out)!r}, **{{f'{{b}}_{{k}}': v for b, d in got.items() "
        "for k, v in d.items()})\n",
        other_cpus()[cpu],
    )
    saved = np.load(out)
    bit_equal = []
    for backend in ("numpy", "sklearn"):
        got = {k: saved[f"{backend}_{k}"] for k in ("tasks", "final_means", "fits")}
        assert_continues_the_legacy_run(got, backend)
        expected = np.load(LEGACY_DATA / f"legacy_alp_gmm_{backend}.npz")["tasks"]
        bit_equal.append(np.array_equal(got["tasks"], expected))
    assert not all(bit_equal), f"{cpu} computed exactly as the fixture's CPU: no evidence"


def test_samples_follow_alp_and_stay_in_box():
    teacher = new_teacher(rho=0.0)
    # One Gaussian with no progress, one with progress: only the second is sampled.
    means = np.array([[0.5, 1.0, 0.0], [2.5, 5.0, 0.4]])
    covariances = np.stack([np.diag([0.01, 0.01, 1e-4])] * 2)
    teacher.fits.append((0, ALPMixture(np.array([0.9, 0.1]), means, covariances)))
    tasks = np.array([teacher.sample_task() for _ in range(500)])
    assert np.all(tasks >= LOW) and np.all(tasks <= HIGH)
    assert np.allclose(tasks.mean(axis=0), [2.5, 5.0], atol=0.05)


def test_uniform_pick_when_no_gaussian_has_progress():
    mixture = ALPMixture(np.array([0.5, 0.5]), np.zeros((2, 3)), np.stack([np.eye(3)] * 2))
    rng = np.random.default_rng(0)
    picks = [mixture.pick(rng) for _ in range(2000)]
    assert 0.45 < np.mean(picks) < 0.55


def test_clipping_keeps_wide_gaussians_inside_the_box():
    teacher = new_teacher(rho=0.0)
    means = np.array([[3.0, 6.0, 0.5], [0.0, 0.0, 0.5]])
    covariances = np.stack([np.diag([4.0, 9.0, 0.01])] * 2)
    teacher.fits.append((0, ALPMixture(np.array([0.5, 0.5]), means, covariances)))
    tasks = np.array([teacher.sample_task() for _ in range(2000)])
    assert tasks.min() >= 0 and np.all(tasks.max(axis=0) <= HIGH)


def test_export_prior_is_versioned_json_with_r_raw(first_run):
    teacher, prior = first_run
    decoded = json.loads(json.dumps(prior.to_dict()))
    assert decoded["format"] == "classroom.prior" and decoded["version"] == 1
    assert decoded["task_space"] == {"low": LOW, "high": HIGH}
    assert len(decoded["gmms"]) == teacher.fit_count == 12
    # R_raw[t]: mean of the last 50 normalised returns while GMM t was current.
    rewards = teacher.history.rewards
    for t, gmm in enumerate(decoded["gmms"]):
        end = decoded["gmms"][t + 1]["episode"] if t + 1 < len(decoded["gmms"]) else 3000
        assert gmm["reward_mean"] == pytest.approx(np.mean(rewards[end - 50 : end]))
    # The last GMM was fitted at episode 3000: no episode under it, the 50 before stand in.
    assert decoded["gmms"][-1]["episode"] == 3000


def test_alp_gmm_beats_random_on_the_toy_student():
    scores = {}
    for name in ("alp-gmm", "random"):
        results = []
        for seed in range(2):
            student = ToyStudent(LOW, HIGH, seed=seed)
            teacher = make_teacher(name, LOW, HIGH, seed, TOY_REWARDS)
            drive(teacher, student, 5000)
            results.append(student.score())
        scores[name] = np.mean(results)
    assert scores["alp-gmm"] > scores["random"] + 3


def test_hyperparameter_validation():
    for kwargs, message in [
        ({"rho": 1.5}, "rho must be a probability"),
        ({"fit_rate": 5}, "fit_rate"),
        ({"min_components": 1}, "min_components"),
        ({"max_components": 1}, "min_components"),
        ({"em_max_iter": 0}, "em_max_iter"),
    ]:
        with pytest.raises(ValueError, match=message):
            new_teacher(**kwargs)

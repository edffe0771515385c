"""Self-Paced Deep RL (SPDL, Klink et al. 2020) as TeachMyAgent runs it.

The reference is the code behind TeachMyAgent's benchmark (flowersteam/TeachMyAgent
``TeachMyAgent/teachers/algos/self_paced_teacher.py``, itself taken from psclklnk/spdl,
with ``teachers/utils/conjugate_gradient.py``, ``gaussian_torch_distribution.py`` and
``alpha_functions.py``; its defaults from ``run_utils/teacher_args_handler.py``). Where the
paper and that code differ this follows the code; docs/teachers-in-detail.md lists each
choice and its source.

The curriculum is one Gaussian over the task box, ``p_nu(c) = N(mu, L L^T)`` with ``L``
lower triangular, parametrised as the reference does: ``nu = (mu, log diag L, the strictly
lower entries of L)`` (row-major ``tril_indices(d, -1)`` order). A task is a draw of it,
clipped to the box. It starts at ``initial_mean`` (default: uniform in the box) with a
standard deviation of ``initial_std`` (10 %) of each dimension's width, and is moved
toward the target ``N(target_mean, (target_std * width)^2)`` (default: the box's centre,
25 % of the width, i.e. the whole box).

Every episode's initial observation and task go into a buffer (the latest
``max_context_buffer_size``). The reference counts environment steps: when the count
passes a multiple of ``sp_update_frequency`` at or after ``sp_update_offset``, and at
least one episode ended since the previous update, it asks the student for the *value*
of each buffered initial observation under its current policy, ``V(s_0(c_i))``, and takes
one step (then empties the buffer, ``reset_contexts``):

    alpha = zeta * max(mean(V), 0) / max(KL(p_nu || mu_target), 1e-10), capped at 1e5
            (0 for the first ``alpha_offset`` updates: PercentageAlphaFunction)
    maximise  L(nu) = mean_i[ p_nu(c_i) / p_old(c_i) * V_i ] - alpha * KL(p_nu || target)
    subject to  KL(p_old || p_nu) <= max_kl

with one natural-gradient step: the conjugate gradient solves ``(F + damping) x = grad
L`` (``F`` the Fisher matrix, the Hessian of ``KL(p_old || p_nu)`` at ``nu_old``), the
step is scaled so that its quadratic KL is ``max_kl``, and a backtracking line search
halves it (up to ``line_search_steps`` times) until the step's KL is at most 1.5 x
``max_kl`` *or* the objective did not decrease (the reference's condition, an ``or``);
failing that, the distribution stays where it was. Values that are all low give
``alpha = 0`` and no gradient: the distribution holds (the reference skips a gradient of
norm below 1e-10). With ``std_lower_bound`` set, a distribution still farther than
``kl_threshold`` from the target keeps every diagonal entry of ``L`` at least that.

Here the step is computed in closed form with numpy in float64 (the reference uses
torch autograd in float32): the gradient, the Fisher-vector products and the KLs of a
Gaussian are exact formulas, so the update is deterministic and needs no torch; tests
check both against torch autograd.

What the student provides: each report's episode steps and initial observation
(:class:`~teacher_service.teachers.base.EpisodeData`), and, when :meth:`value_request`
returns observations, their values in ``EpisodeData.values``. The service asks for them
over the wire (``ValueRequest`` in the proto); in-process, a value estimator set with
:meth:`SelfPacedTeacher.set_value_estimator` answers (as ``TeacherController.
set_value_estimator`` does in the reference), and plain :meth:`update` counts one step per
episode with the task itself as the initial observation.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np

from teacher_service.teachers.base import CurriculumState, EpisodeData, GaussianView, Teacher
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = ["MAX_OBSERVATION_SIZE", "SelfPacedTeacher", "ValueEstimator"]

MAX_OBSERVATION_SIZE = 1 << 16
"""Values in one initial observation (the service bounds it further: a value request of
the whole buffer must fit in one message)."""

ValueEstimator = Callable[[np.ndarray], Sequence[float] | np.ndarray]
"""``values(observations)``: one value per row of the ``(n, observation size)`` array."""

_GRADIENT_FLOOR = 1e-10
"""A smaller gradient norm skips the step (the reference's ``cg_step``)."""
_KL_FLOOR = 1e-10
_ALPHA_CAP = 1e5
_ACCEPTED_KL = 1.5
"""The line search accepts a step whose KL is at most this many times ``max_kl``."""


class SelfPacedTeacher(Teacher):
    """SPDL: a Gaussian curriculum moved toward a target by KL-constrained steps."""

    name = "self-paced"
    needs_values: ClassVar[bool] = True

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        sp_update_frequency: int = 100_000,
        sp_update_offset: int = 200_000,
        alpha_offset: int = 0,
        zeta: float = 0.05,
        max_kl: float = 0.8,
        std_lower_bound: float | None = None,
        kl_threshold: float | None = None,
        max_context_buffer_size: int = 1000,
        reset_contexts: bool = True,
        initial_mean: Sequence[float] | None = None,
        initial_std: float = 0.1,
        target_mean: Sequence[float] | None = None,
        target_std: float = 0.25,
        cg_iterations: int = 10,
        cg_damping: float = 1e-2,
        cg_residual_tol: float = 1e-10,
        line_search_steps: int = 10,
    ) -> None:
        """
        Args:
            sp_update_frequency: environment steps between updates (100,000).
            sp_update_offset: steps before the first update (200,000).
            alpha_offset: updates with ``alpha = 0`` (no pull toward the target) first (0).
            zeta: the target's weight in alpha, relative to the mean value (0.05).
            max_kl: KL bound of one step between the old and the new distribution (0.8,
                the benchmark's; the class's own default in the reference is 0.1).
            std_lower_bound: smallest diagonal entry of ``L`` (task units) while the
                distribution is farther than ``kl_threshold`` from the target; unset: none.
            kl_threshold: see ``std_lower_bound``; the two are set together or not at all.
            max_context_buffer_size: initial observations and tasks kept for an update.
            reset_contexts: empty the buffer at each update (True).
            initial_mean: the first mean, in unit-box coordinates; unset: uniform in the box.
            initial_std: the first standard deviation, as a fraction of each width (0.1).
            target_mean: the target's mean in unit-box coordinates; unset: the centre.
            target_std: the target's standard deviation, a fraction of each width (0.25).
            cg_iterations, cg_damping, cg_residual_tol, line_search_steps: the natural
                gradient step (10, 0.01, 1e-10, 10, the reference's).
        """
        super().__init__(low, high, seed, reward_range)
        if (std_lower_bound is None) != (kl_threshold is None):
            raise ValueError(
                "hyperparameters std_lower_bound and kl_threshold are set together "
                f"(got std_lower_bound={std_lower_bound}, kl_threshold={kl_threshold})"
            )
        self.sp_update_frequency = int(sp_update_frequency)
        self.sp_update_offset = int(sp_update_offset)
        self.alpha_offset = int(alpha_offset)
        self.zeta = float(zeta)
        self.max_kl = float(max_kl)
        self.std_lower_bound = None if std_lower_bound is None else float(std_lower_bound)
        self.kl_threshold = None if kl_threshold is None else float(kl_threshold)
        self.max_context_buffer_size = int(max_context_buffer_size)
        self.reset_contexts = bool(reset_contexts)
        self.initial_mean = None if initial_mean is None else [float(x) for x in initial_mean]
        self.initial_std = float(initial_std)
        self.target_mean = None if target_mean is None else [float(x) for x in target_mean]
        self.target_std = float(target_std)
        self.cg_iterations = int(cg_iterations)
        self.cg_damping = float(cg_damping)
        self.cg_residual_tol = float(cg_residual_tol)
        self.line_search_steps = int(line_search_steps)
        for label, point in (("initial_mean", initial_mean), ("target_mean", target_mean)):
            if point is not None and len(point) != self.space.dim:
                raise ValueError(
                    f"hyperparameter {label} needs {self.space.dim} numbers, got {len(point)}"
                )

        d = self.space.dim
        width = self.space.width
        if self.initial_mean is None:
            start = self.space.uniform(self._rng)  # the reference's random subspace
        else:
            start = self.space.denormalise(np.array(self.initial_mean))
        centre = np.full(d, 0.5) if self.target_mean is None else np.array(self.target_mean)
        self.mean = start
        self.chol = _flat(np.log(self.initial_std * width), d)
        self.target = (self.space.denormalise(centre), _flat(np.log(self.target_std * width), d))
        self.steps = 0
        """Environment steps reported so far."""
        self.since_update = 0
        """Episodes reported since the latest update (the reference's discounted sums)."""
        self.iterations = 0
        """Updates run (each with the student's values)."""
        self.moves = 0
        """Updates that moved the distribution (the curriculum version)."""
        self._buffer: deque[tuple[np.ndarray, np.ndarray]] = deque(
            maxlen=self.max_context_buffer_size
        )
        """(initial observation, task) of the buffered episodes, oldest first."""
        self.alpha = 0.0
        """The latest update's alpha (for the curriculum state)."""
        self.step_kl = 0.0
        """KL(old || new) of the latest update's step (0 when it did not move)."""
        self.step_gain = 0.0
        """How much that step raised the objective (the line search accepts a step whose
        KL exceeds 1.5 x max_kl when this is >= 0, as the reference does)."""
        self._value_estimator: ValueEstimator | None = None
        self._factor: tuple[np.ndarray, np.ndarray] | None = None
        """(chol, L) of the latest draw: L is built again only when chol changed."""

    # -- the student's part ------------------------------------------------------------

    def set_value_estimator(self, estimator: ValueEstimator | None) -> None:
        """In-process use: ``estimator(observations) -> values`` answers the updates of
        :meth:`update` and of :meth:`update_episode` without values (not state: set it
        again on a restored teacher)."""
        self._value_estimator = estimator

    def value_request(self, episode: EpisodeData) -> np.ndarray | None:
        """The buffered initial observations (oldest first) whose values the report of
        ``episode`` needs before it can be applied: not None exactly when that report
        reaches an update point. Changes nothing; ``ValueError`` for a bad episode."""
        self._check_episode(episode)
        if not self._update_due(episode.steps):
            return None
        return self.observations

    def most_values(self) -> int:
        return self.max_context_buffer_size

    def update(self, task: object, reward: object) -> None:
        """One episode of one step whose initial observation is the task itself; at an
        update point the values come from :meth:`set_value_estimator`'s estimator."""
        checked = self.space.validate_task(task)
        self.update_episode(checked, reward, EpisodeData(1, checked))

    def update_episode(self, task: object, reward: object, episode: EpisodeData) -> None:
        """Apply one reported episode; ``episode.values`` answers :meth:`value_request`
        (without them, the estimator of :meth:`set_value_estimator` is asked). Raises
        ``ValueError`` changing nothing for a bad task, reward, episode or values."""
        checked = self.space.validate_task(task)
        self.reward_range.validate(reward)  # SPDL does not use returns; still checked
        observation = self._check_episode(episode)
        values = None
        if self._update_due(episode.steps):
            values = self._values_for(episode)
        self._apply(checked, observation, episode.steps, values)

    @property
    def observations(self) -> np.ndarray:
        """The buffered initial observations, one per row, oldest first (a copy)."""
        if not self._buffer:
            return np.zeros((0, 0))
        return np.array([observation for observation, _ in self._buffer])

    @property
    def contexts(self) -> np.ndarray:
        """The buffered tasks, row for row with :attr:`observations` (a copy)."""
        if not self._buffer:
            return np.zeros((0, self.space.dim))
        return np.array([task for _, task in self._buffer])

    # -- introspection -----------------------------------------------------------------

    def curriculum_version(self) -> int:
        return self.moves

    def next_update_at(self) -> int:
        """The step count whose passing triggers the next update."""
        start = max(self.steps + 1, self.sp_update_offset)
        frequency = self.sp_update_frequency
        return -(-start // frequency) * frequency

    def curriculum_state(self) -> CurriculumState:
        cholesky = _cholesky(self.chol, self.space.dim)
        covariance = cholesky @ cholesky.T
        view = GaussianView(
            weight=1.0,
            mean=tuple(float(x) for x in self.mean),
            covariance=tuple(tuple(float(x) for x in row) for row in covariance),
            alp=0.0,
            source=self.name,
        )
        return CurriculumState(
            self.name,
            self.episodes,
            fit_count=0,
            random_ratio=0.0,
            gaussians=(view,),
            extra={
                "kl_to_target": self.kl_to_target(),
                "alpha": self.alpha,
                "step_kl": self.step_kl,
                "step_gain": self.step_gain,
                "updates": float(self.iterations),
                "moves": float(self.moves),
                "steps": float(self.steps),
                "buffered": float(len(self._buffer)),
                "next_update_at": float(self.next_update_at()),
            },
        )

    def kl_to_target(self) -> float:
        """KL(p_nu || target) now."""
        d = self.space.dim
        target_mean, target_chol = self.target
        return _kl(self.mean, _cholesky(self.chol, d), target_mean, _cholesky(target_chol, d))

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "sp_update_frequency": self.sp_update_frequency,
            "sp_update_offset": self.sp_update_offset,
            "alpha_offset": self.alpha_offset,
            "zeta": self.zeta,
            "max_kl": self.max_kl,
            "std_lower_bound": self.std_lower_bound,
            "kl_threshold": self.kl_threshold,
            "max_context_buffer_size": self.max_context_buffer_size,
            "reset_contexts": self.reset_contexts,
            "initial_mean": self.initial_mean,
            "initial_std": self.initial_std,
            "target_mean": self.target_mean,
            "target_std": self.target_std,
            "cg_iterations": self.cg_iterations,
            "cg_damping": self.cg_damping,
            "cg_residual_tol": self.cg_residual_tol,
            "line_search_steps": self.line_search_steps,
        }

    # -- the algorithm -------------------------------------------------------------------

    def _update_due(self, steps: int) -> bool:
        """Whether an episode of ``steps`` steps passes an update point with something to
        update from (the reference skips an update whose buffers are empty)."""
        passes = self.steps + steps >= self.next_update_at()
        return passes and self.since_update > 0 and len(self._buffer) > 0

    def _values_for(self, episode: EpisodeData) -> np.ndarray:
        count = len(self._buffer)
        values: Sequence[float] | np.ndarray | None = episode.values
        if values is None:
            if self._value_estimator is None:
                raise ValueError(
                    f"teacher {self.name!r} needs the student's values of its {count} "
                    "buffered initial observations at this update (value_request); pass "
                    "them in EpisodeData.values or set a value estimator"
                )
            values = self._value_estimator(self.observations)
        checked = np.asarray(values, dtype=np.float64).reshape(-1)
        if checked.size != count:
            raise ValueError(
                f"teacher {self.name!r} asked for {count} values (one per buffered initial "
                f"observation), got {checked.size}"
            )
        if not np.all(np.isfinite(checked)):
            raise ValueError(f"values must be finite, got {checked.tolist()[:8]}...")
        return checked + 0.0

    def _check_episode(self, episode: EpisodeData) -> np.ndarray:
        steps = episode.steps
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
            raise ValueError(
                f"teacher {self.name!r} counts environment steps: a report needs the "
                f"episode's steps (>= 1), got {steps!r}"
            )
        if episode.initial_observation is None:
            raise ValueError(
                f"teacher {self.name!r} needs each episode's initial observation "
                "(EpisodeResult.initial_observation)"
            )
        try:
            observation = np.asarray(episode.initial_observation, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as error:
            raise ValueError(f"initial observation must be numbers: {error}") from None
        if not 0 < observation.size <= MAX_OBSERVATION_SIZE:
            raise ValueError(
                f"initial observation must have 1 to {MAX_OBSERVATION_SIZE} values, "
                f"got {observation.size}"
            )
        if not np.all(np.isfinite(observation)):
            raise ValueError("initial observation must be finite")
        known = self._buffer[0][0].size if self._buffer else observation.size
        if observation.size != known:
            raise ValueError(
                f"initial observation has {observation.size} values; this student's "
                f"earlier ones have {known}"
            )
        return observation + 0.0

    def _apply(
        self, task: np.ndarray, observation: np.ndarray, steps: int, values: np.ndarray | None
    ) -> None:
        """(Validated.) Count the steps, update if due, then buffer this episode: the
        reference updates mid-episode, before the running episode joins the buffer."""
        if values is not None:
            self._step(values)
            self.iterations += 1
            self.since_update = 0
            if self.reset_contexts:
                self._buffer.clear()
        self.steps += int(steps)
        self._buffer.append((observation, task.copy()))  # the oldest leaves a full buffer
        self.since_update += 1
        self.episodes += 1

    def _step(self, values: np.ndarray) -> None:
        """One KL-constrained natural-gradient step (the reference's ``cg_step``) from
        the buffered tasks and their values, then the standard-deviation floor."""
        d = self.space.dim
        contexts = self.contexts
        old = np.concatenate([self.mean, self.chol])
        old_mean, old_l = self.mean, _cholesky(self.chol, d)
        target_mean, target_chol = self.target
        target_l = _cholesky(target_chol, d)
        old_log_p = _log_pdf(contexts, old_mean, old_l)
        kl_now = _kl(old_mean, old_l, target_mean, target_l)
        self.alpha = alpha = self._alpha(self.iterations + 1, float(np.mean(values)), kl_now)

        def objective(theta: np.ndarray) -> float:
            mean, cholesky = theta[:d], _cholesky(theta[d:], d)
            ratio = np.exp(_log_pdf(contexts, mean, cholesky) - old_log_p)
            return float(np.mean(ratio * values)) - alpha * _kl(
                mean, cholesky, target_mean, target_l
            )

        gradient = _log_pdf_gradient(contexts, old_mean, old_l, values / len(values))
        gradient -= alpha * _kl_gradient(old_mean, old_l, target_mean, target_l)
        norm = float(np.linalg.norm(gradient))
        new, self.step_kl, self.step_gain = old, 0.0, 0.0
        if math.isfinite(norm) and norm >= _GRADIENT_FLOOR:
            # (The reference skips a smaller gradient, and raises on NaN: values are finite.)
            new, self.step_kl, self.step_gain = self._line_search(old, gradient, objective, old_l)
        self.mean, self.chol = new[:d].copy(), new[d:].copy()
        if self.std_lower_bound is not None and self.kl_to_target() > (self.kl_threshold or 0):
            floor = math.log(self.std_lower_bound)
            self.chol[:d] = np.maximum(self.chol[:d], floor)
        if not np.array_equal(np.concatenate([self.mean, self.chol]), old):
            self.moves += 1

    def _line_search(
        self,
        old: np.ndarray,
        gradient: np.ndarray,
        objective: Callable[[np.ndarray], float],
        old_l: np.ndarray,
    ) -> tuple[np.ndarray, float, float]:
        """The accepted parameters, the step's KL and its gain (``old``, 0, 0: none)."""
        d = self.space.dim

        def fisher(p: np.ndarray) -> np.ndarray:
            return _fisher_vector(p, old_l) + self.cg_damping * p

        direction = _conjugate_gradient(gradient, fisher, self.cg_iterations, self.cg_residual_tol)
        if not np.all(np.isfinite(direction)):
            return old, 0.0, 0.0
        quadratic = 0.5 * float(direction @ fisher(direction))
        if not quadratic > 0 or not math.isfinite(quadratic):
            return old, 0.0, 0.0
        full_step = direction / math.sqrt(quadratic / self.max_kl)
        before = objective(old)
        old_mean = old[:d]
        size = 1.0
        for _ in range(self.line_search_steps):
            theta = old + full_step * size
            improvement = objective(theta) - before
            kl = _kl(old_mean, old_l, theta[:d], _cholesky(theta[d:], d))
            if kl <= self.max_kl * _ACCEPTED_KL or improvement >= 0:
                return theta, kl, improvement
            size *= 0.5
        return old, 0.0, 0.0  # the reference: "KL-Divergence bound violation after linesearch"

    def _alpha(self, iteration: int, average_value: float, kl: float) -> float:
        """The reference's PercentageAlphaFunction(alpha_offset, zeta)."""
        if iteration < self.alpha_offset:
            return 0.0
        return min(self.zeta * max(average_value, 0.0) / max(kl, _KL_FLOOR), _ALPHA_CAP)

    # -- the state-dict protocol ---------------------------------------------------------

    def _sample(self) -> np.ndarray:
        if self._factor is None or not np.array_equal(self._factor[0], self.chol):
            self._factor = (self.chol.copy(), _cholesky(self.chol, self.space.dim))
        draw = self.mean + self._factor[1] @ self._rng.standard_normal(self.space.dim)
        return self.space.clip(draw)

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        # Only reached through Teacher._record (composite teachers): one step per episode.
        episode = EpisodeData(1, task)
        observation = self._check_episode(episode)
        values = self._values_for(episode) if self._update_due(1) else None
        self._apply(task, observation, 1, values)
        self.episodes -= 1  # _record counts the episode itself

    def _state(self) -> dict[str, Any]:
        target_mean, target_chol = self.target
        return {
            "mean": self.mean.copy(),
            "chol": self.chol.copy(),
            "target_mean": target_mean.copy(),
            "target_chol": target_chol.copy(),
            "steps": self.steps,
            "since_update": self.since_update,
            "iterations": self.iterations,
            "moves": self.moves,
            "observations": self.observations,
            "contexts": self.contexts,
            "alpha": self.alpha,
            "step_kl": self.step_kl,
            "step_gain": self.step_gain,
        }

    def _restore(self, state: dict[str, Any]) -> None:
        d = self.space.dim
        size = d + d * (d - 1) // 2

        def vector(key: str, length: int) -> np.ndarray:
            value = np.array(state[key], dtype=np.float64)
            if value.shape != (length,) or not np.all(np.isfinite(value)):
                raise ValueError(f"{key} must be {length} finite numbers")
            return value

        mean, chol = vector("mean", d), vector("chol", size)
        target = (vector("target_mean", d), vector("target_chol", size))
        observations = np.array(state["observations"], dtype=np.float64)
        contexts = np.array(state["contexts"], dtype=np.float64)
        if observations.ndim != 2 or contexts.shape != (len(observations), d):
            raise ValueError("the buffered observations and tasks do not match")
        if len(observations) > self.max_context_buffer_size:
            raise ValueError("more buffered episodes than max_context_buffer_size")
        counts = [int(state[k]) for k in ("steps", "since_update", "iterations", "moves")]
        if min(counts) < 0:
            raise ValueError("counts must be non-negative")
        alpha, step_kl, step_gain = (float(state[k]) for k in ("alpha", "step_kl", "step_gain"))
        self.mean, self.chol, self.target = mean, chol, target
        self._buffer = deque(
            zip(observations, contexts, strict=True), maxlen=self.max_context_buffer_size
        )
        self.steps, self.since_update, self.iterations, self.moves = counts
        self.alpha, self.step_kl, self.step_gain = alpha, step_kl, step_gain


# -- a Gaussian N(mean, L L^T), L lower triangular, in the reference's parameters --------


def _flat(log_diagonal: np.ndarray, d: int) -> np.ndarray:
    """Flat Cholesky parameters of a diagonal factor: log diag, then zeros off it."""
    return np.concatenate([np.asarray(log_diagonal, dtype=np.float64), np.zeros(d * (d - 1) // 2)])


@functools.cache
def _lower(d: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.tril_indices(d, k=-1)``: the order of the flat strictly-lower entries."""
    return np.tril_indices(d, k=-1)


def _cholesky(flat: np.ndarray, d: int) -> np.ndarray:
    """``L`` from ``(log diag L, strictly lower entries)`` (``to_tril_matrix``)."""
    cholesky = np.diag(np.exp(flat[:d]))
    cholesky[_lower(d)] = flat[d:]
    return cholesky


def _solve_lower(cholesky: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    return np.linalg.solve(cholesky, rhs)


def _log_pdf(points: np.ndarray, mean: np.ndarray, cholesky: np.ndarray) -> np.ndarray:
    d = mean.size
    z = _solve_lower(cholesky, (points - mean).T)
    log_det = float(np.sum(np.log(np.diag(cholesky))))
    return -0.5 * d * math.log(2 * math.pi) - log_det - 0.5 * np.sum(z * z, axis=0)


def _kl(mean0: np.ndarray, l0: np.ndarray, mean1: np.ndarray, l1: np.ndarray) -> float:
    """KL(N(mean0, l0 l0^T) || N(mean1, l1 l1^T))."""
    d = mean0.size
    m = _solve_lower(l1, l0)
    y = _solve_lower(l1, mean1 - mean0)
    log_ratio = float(np.sum(np.log(np.diag(l1))) - np.sum(np.log(np.diag(l0))))
    return 0.5 * (float(np.sum(m * m)) + float(y @ y) - d) + log_ratio


def _chol_gradient(matrix: np.ndarray, cholesky: np.ndarray, diagonal_term: float) -> np.ndarray:
    """The gradient in ``(log diag, lower)`` of a function whose gradient in the lower
    entries of ``L`` is ``tril(matrix) - diagonal_term * diag(1 / L_kk)``."""
    d = cholesky.shape[0]
    diagonal = np.diag(matrix) * np.diag(cholesky) - diagonal_term
    return np.concatenate([diagonal, matrix[_lower(d)]])


def _log_pdf_gradient(
    points: np.ndarray, mean: np.ndarray, cholesky: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """sum_i weights_i * grad_nu log p_nu(points_i)."""
    z = _solve_lower(cholesky, (points - mean).T)  # d x n
    a = _solve_lower(cholesky.T, z)  # L^-T z
    matrix = (a * weights) @ z.T
    return np.concatenate([a @ weights, _chol_gradient(matrix, cholesky, float(np.sum(weights)))])


def _kl_gradient(
    mean0: np.ndarray, l0: np.ndarray, mean1: np.ndarray, l1: np.ndarray
) -> np.ndarray:
    """grad_nu KL(p_nu || N(mean1, l1 l1^T)) at nu = (mean0, l0)."""
    precision_times = _solve_lower(l1.T, _solve_lower(l1, np.column_stack([mean0 - mean1, l0])))
    return np.concatenate([precision_times[:, 0], _chol_gradient(precision_times[:, 1:], l0, 1.0)])


def _fisher_vector(p: np.ndarray, cholesky: np.ndarray) -> np.ndarray:
    """F p: the Hessian of KL(p_old || p_nu) at nu = old, times ``p`` (the reference's
    double backward pass), in closed form."""
    d = cholesky.shape[0]
    p_mean, p_log_diag, p_lower = p[:d], p[d : 2 * d], p[2 * d :]
    d_l = np.diag(p_log_diag * np.diag(cholesky))
    d_l[_lower(d)] = p_lower
    d_sigma = d_l @ cholesky.T + cholesky @ d_l.T

    def precision(x: np.ndarray) -> np.ndarray:
        return _solve_lower(cholesky.T, _solve_lower(cholesky, x))

    k = precision(precision(d_sigma).T)  # S^-1 dS S^-1 (symmetric)
    w = k @ cholesky
    return np.concatenate([precision(p_mean), _chol_gradient(w, cholesky, 0.0)])


def _conjugate_gradient(
    b: np.ndarray, product: Callable[[np.ndarray], np.ndarray], iterations: int, tol: float
) -> np.ndarray:
    """The reference's ``_conjugate_gradient``: ``iterations`` steps from 0, stopping once
    the squared residual is below ``tol``.

    Faithful to a quirk of that code: its ``p`` and ``r`` start as two numpy views of one
    torch tensor (``b.detach().cpu().numpy()`` twice), so the in-place ``r -= v * z`` of
    the first iteration changes ``p`` too, and its first new direction is ``(1 + beta) r``
    instead of ``r + beta p`` (later ones are textbook: ``p`` is a new array by then).
    """
    r = b.copy()
    p = r  # the same array, as in the reference (see above)
    x = np.zeros_like(b)
    r2 = float(r @ r)
    for _ in range(iterations):
        z = product(p)
        curvature = float(p @ z)
        if curvature == 0:
            break
        v = r2 / curvature
        x += v * p
        r -= v * z  # in place: p follows while it is r
        r2_new = float(r @ r)
        p = r + (r2_new / r2) * p
        r2 = r2_new
        if r2 < tol:
            break
    return x

"""The interface every curriculum teacher implements.

A teacher proposes tasks (``sample_task``) and learns from (task, return) pairs
(``update``). It is deterministic given its seed and the sequence of calls, and its
whole state round-trips through ``state_dict``/``load_state_dict`` as plain values and
numpy arrays (no pickle), so the teacher service can store it and a restored teacher
continues exactly as the original would have.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from teacher_service.teachers.prior import Prior
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE, RewardRange, TaskSpace

__all__ = [
    "STATE_FORMAT",
    "STATE_VERSION",
    "CurriculumState",
    "EpisodeData",
    "GaussianView",
    "Teacher",
]

STATE_FORMAT = "classroom.teacher-state"
STATE_VERSION = 1


@dataclass(frozen=True)
class GaussianView:
    """One Gaussian of the current curriculum, in task coordinates."""

    weight: float
    """Mixture weight from the fit (IN/AGAIN pick by ALP, not by weight)."""
    mean: tuple[float, ...]
    """Mean over the task dimensions."""
    covariance: tuple[tuple[float, ...], ...]
    """Covariance over the task dimensions."""
    alp: float
    """Learning progress LP_kt: the ALP coordinate of the mean (0 for the Oracle)."""
    source: str
    """``"alp-gmm"`` (a live fit), ``"in"`` (an expert-curriculum niche) or ``"oracle"``."""


@dataclass(frozen=True)
class CurriculumState:
    """What a teacher is doing now: the answer to "what is my current curriculum"."""

    algorithm: str
    episodes: int
    """Number of updates (reported episodes) so far."""
    fit_count: int
    """Number of ALP-GMM fits so far (0 for teachers that never fit)."""
    random_ratio: float
    """Probability that the next task is drawn uniformly in the box."""
    gaussians: tuple[GaussianView, ...] = ()
    """The mixture tasks are currently drawn from; empty while sampling uniformly."""
    in_index: int | None = None
    """Current position in the expert curriculum C (IN/AGAIN; Oracle: its step)."""
    in_length: int | None = None
    """Length of C (IN/AGAIN; Oracle: number of positions)."""
    extra: dict[str, float] = field(default_factory=dict)
    """Teacher-specific numbers (e.g. IN-R's window mean and current threshold)."""


@dataclass(frozen=True, eq=False)
class EpisodeData:
    """What a report carries besides its task and return, for a teacher that reads it
    (:attr:`Teacher.needs_values`): the episode's length and its initial observation, and
    the student's answer to :meth:`Teacher.value_request`."""

    steps: int = 0
    """Environment steps the episode took (0: not given)."""
    initial_observation: np.ndarray | None = None
    """The observation the episode started from, flattened."""
    values: np.ndarray | None = None
    """The student's values (current policy) of the observations that
    :meth:`Teacher.value_request` returned for this report, in that order."""
    success: bool | None = None
    """Whether the episode reached its goal, where the trainer says so (None: not given);
    read by a teacher that :attr:`Teacher.reads_success`."""


@dataclass(frozen=True)
class PretestAnswer:
    """What a teacher that takes a pre-test (:attr:`Teacher.takes_pretest`) answers."""

    restart_student: bool
    """The trainer should re-initialise the learner."""


class Teacher(ABC):
    """Base class: validation, normalisation, RNG and the state-dict protocol."""

    name: ClassVar[str]
    takes_pretest: ClassVar[bool] = False
    """A teacher that chooses from a pre-test (classroom teaching): the service hands it a
    student's PRETEST returns through :meth:`receive_pretest`. Hooks are the class's, so
    that the service asks the teacher rather than its type."""

    def receive_pretest(self, profile: object) -> PretestAnswer:
        """Take a pre-test's returns (only where :attr:`takes_pretest`)."""
        raise ValueError(f"teacher {self.name!r} takes no pre-test")

    needs_values: ClassVar[bool] = False
    """A teacher that reads each report's :class:`EpisodeData` (steps, initial
    observation) and may need the student's value estimates before it can apply one
    (:meth:`value_request`; Self-Paced). The service stores that data with the report and
    asks the student for the values; for the other teachers it is never read."""

    reads_success: ClassVar[bool] = False
    """A teacher that learns from each episode's binary success (GoalGAN, Setter-Solver):
    the service hands it the report's ``success`` when the trainer gives one (through
    :meth:`update_episode`) and logs it with the report; without one the teacher decides
    from the return."""

    def value_request(self, episode: EpisodeData) -> np.ndarray | None:
        """Observations, one per row, whose values the report of ``episode`` needs (pass
        them in ``EpisodeData.values`` to :meth:`update_episode`); None when it needs
        none. Changes nothing; ``ValueError`` for episode data the teacher cannot use."""
        return None

    def most_values(self) -> int:
        """The most observations one :meth:`value_request` returns (0: it never asks)."""
        return 0

    def update_episode(self, task: object, reward: object, episode: EpisodeData) -> None:
        """:meth:`update` with the report's :class:`EpisodeData` (which only a teacher
        that :attr:`needs_values` or :attr:`reads_success` reads)."""
        self.update(task, reward)

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.space = TaskSpace.from_bounds(low, high)
        self.reward_range = RewardRange.from_pair(reward_range)
        self.seed = int(seed)
        self.episodes = 0
        self._rng = np.random.default_rng(np.random.SeedSequence(self.seed))

    # -- the public protocol -------------------------------------------------------

    def sample_task(self) -> np.ndarray:
        """Propose the next task: a float64 vector inside the box."""
        return self._sample()

    def update(self, task: object, reward: object) -> None:
        """Learn from one episode: the task it ran and its raw return.

        Raises ``ValueError`` (leaving the teacher untouched) when the task has the wrong
        dimension, is not finite or lies outside the box, or the reward is not finite.
        """
        checked_task = self.space.validate_task(task)
        raw = self.reward_range.validate(reward)
        self._record(checked_task, raw)

    def learn_issued(
        self, task: np.ndarray, reward: float, episode: EpisodeData | None = None
    ) -> None:
        """Learn from the episode of a task this teacher issued, whose return the caller
        has checked (a finite float): what the teacher service calls, which validates a
        report once at its edge. The task is the teacher's own draw (or the logged one a
        replay restores), so it is not validated again; episode data still is, by the
        teachers that read it (:meth:`update_episode`)."""
        # Clipped onto the box (a copy), as update's check did: a draw may sit an ulp
        # outside it (the legacy oracle's denormalised corner), and no teacher keeps a
        # reference to the registry's own array.
        task = self.space.clip(task)
        if episode is None and not self.needs_values:
            self._record(task, reward)
        else:
            self.update_episode(task, reward, episode if episode is not None else EpisodeData())

    def _record(self, task: np.ndarray, raw_reward: float) -> None:
        """Apply an already validated episode (used by composite teachers too)."""
        self._update(task, raw_reward, self.reward_range.normalise(raw_reward))
        self.episodes += 1

    @abstractmethod
    def curriculum_state(self) -> CurriculumState:
        """The current curriculum: mixture, counts, IN index."""

    def export_prior(self) -> Prior:
        """The C_raw/R_raw prior of this run, for IN/AGAIN (ALP-GMM-based teachers only)."""
        raise ValueError(
            f"teacher {self.name!r} fits no GMMs, so it has no prior to export; "
            "export the prior of an ALP-GMM (or AGAIN) teacher"
        )

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly: plain values and numpy arrays."""
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "algorithm": self.name,
            "task_space": self.space.to_dict(),
            "reward_range": self.reward_range.to_list(),
            "seed": self.seed,
            "episodes": self.episodes,
            "rng": copy.deepcopy(self._rng.bit_generator.state),
            "hyperparameters": self.hyperparameters(),
            "teacher": self._state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a ``state_dict``; on bad input raise ``ValueError`` and change nothing."""
        self._check_state_header(state)
        backup = self.state_dict()
        try:
            self._apply_state(state)
        except (KeyError, TypeError, ValueError, IndexError) as error:
            self._apply_state(backup)
            raise ValueError(f"invalid {self.name} teacher state: {error}") from error

    # -- what subclasses provide ---------------------------------------------------

    @abstractmethod
    def _sample(self) -> np.ndarray: ...

    @abstractmethod
    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        """Record a validated episode; ``reward`` is the normalised return."""

    @abstractmethod
    def _state(self) -> dict[str, Any]: ...

    @abstractmethod
    def _restore(self, state: dict[str, Any]) -> None: ...

    def hyperparameters(self) -> dict[str, Any]:
        """The teacher's named hyperparameters (plain values), as stored in its state."""
        return {}

    # -- introspection (cheap: the service asks after every report) ---------------

    def curriculum_version(self) -> int:
        """A counter that changes exactly when the curriculum changes: a refit, an IN
        advance, the Oracle's move, AGAIN-R's end of the expert curriculum.

        Equal before and after an ``update`` means :meth:`curriculum_state` shows the same
        mixture and position. The service compares it around every report (to tell
        watchers and to snapshot after a change), so teachers override it with a few
        attribute reads; this default builds the whole state.
        """
        state = self.curriculum_state()
        return state.fit_count + (state.in_index or 0)

    def next_update_refits(self) -> bool:
        """True when the next ``update`` will fit a new mixture (10-100 ms of work that
        the service runs off its event loop); False for teachers that never fit."""
        return False

    snapshot_on_change: ClassVar[bool] = True
    """The service snapshots a student right after its curriculum changes, so that a
    restart never re-runs a refit. A teacher whose changes are cheap to replay and whose
    state is large (Setter-Solver: one Adam step a round, 11 MB of networks and moments)
    sets False: it is then snapshotted every ``snapshot_every`` events only, and a restart
    replays the rounds since."""

    def next_sample_trains(self) -> bool:
        """True when the next ``sample_task`` will train networks first (GoalGAN's
        pretraining on its first draw: seconds of work that the service runs off its
        event loop); False for the others."""
        return False

    def use_fitter(self, fitter: Any) -> None:
        """Run this teacher's ALP-GMM refits with ``fitter`` (:mod:`gmm_fit`); teachers
        that fit no GMM ignore it."""
        return None

    # -- helpers -------------------------------------------------------------------

    def _check_state_header(self, state: dict[str, Any]) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"teacher state must be a dict, got {type(state).__name__}")
        if state.get("format") != STATE_FORMAT or state.get("version") != STATE_VERSION:
            raise ValueError(
                f"not a teacher state of format {STATE_FORMAT!r} version {STATE_VERSION}: "
                f"got format={state.get('format')!r} version={state.get('version')!r}"
            )
        if state.get("algorithm") != self.name:
            raise ValueError(
                f"state belongs to a {state.get('algorithm')!r} teacher, not {self.name!r}"
            )
        space = state.get("task_space") or {}
        if not self.space.same_as(space.get("low", []), space.get("high", [])):
            raise ValueError(
                f"state was saved on task space {space}, this teacher's is {self.space.to_dict()}"
            )

    def upgrade_hyperparameters(self, saved: dict[str, Any]) -> dict[str, Any]:
        """Stored hyperparameters of an older state, completed with the values that
        state was computed with (for keys added since)."""
        return saved

    def _apply_state(self, state: dict[str, Any]) -> None:
        saved = self.upgrade_hyperparameters(state.get("hyperparameters", {}))
        if saved != self.hyperparameters():
            raise ValueError(
                f"state was saved with hyperparameters {saved}, "
                f"this teacher has {self.hyperparameters()}"
            )
        rng = np.random.default_rng()
        rng.bit_generator.state = copy.deepcopy(state["rng"])
        episodes = int(state["episodes"])
        self._restore(state["teacher"])
        self._rng = rng
        self.episodes = episodes


def gaussian_views(mixture: Any, weights_override: np.ndarray | None = None) -> tuple:
    """Task-coordinate views of an :class:`ALPMixture` for :class:`CurriculumState`."""
    weights = mixture.weights if weights_override is None else weights_override
    return tuple(
        GaussianView(
            weight=float(weights[i]),
            mean=tuple(float(x) for x in mixture.means[i, :-1]),
            covariance=tuple(
                tuple(float(x) for x in row) for row in mixture.covariances[i, :-1, :-1]
            ),
            alp=float(mixture.means[i, -1]),
            source=mixture.sources[i],
        )
        for i in range(mixture.size)
    )

"""Domain objects of the teacher service: what the registry returns and the client hands out.

Plain frozen dataclasses and numpy arrays, free of gRPC: :mod:`teacher_service.convert`
maps them to and from the proto messages of ``proto/classroom/v1/teacher.proto``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teacher_service.teachers import CurriculumState
from teacher_service.teachers.base import EpisodeData
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = [
    "DEFAULT_REWARD_RANGE",
    "FINAL",
    "PRETEST",
    "Assessment",
    "AssessmentAck",
    "AssessmentPlan",
    "ClassroomChoice",
    "ClassroomInfo",
    "ClassroomSpec",
    "CurriculumView",
    "EpisodeReport",
    "IssuedTask",
    "Neighbour",
    "PoolMember",
    "ReportAck",
    "StudentInfo",
    "TeacherSpec",
    "ValueAnswer",
    "ValueRequest",
]

DEFAULT_REWARD_RANGE = PAPER_REWARD_RANGE
"""The walker's approximate return range in the AGAIN paper (appendix B)."""


@dataclass(frozen=True)
class ClassroomSpec:
    """A classroom's task space and reward range."""

    classroom_id: str
    names: tuple[str, ...]
    """One name per task dimension."""
    low: tuple[float, ...]
    high: tuple[float, ...]
    reward_range: tuple[float, float] = DEFAULT_REWARD_RANGE

    @property
    def dim(self) -> int:
        return len(self.low)


@dataclass(frozen=True)
class TeacherSpec:
    """A student's teacher: algorithm name, seed and hyperparameter overrides."""

    algorithm: str
    seed: int
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    """Plain values: float, int, bool or a list of floats."""


@dataclass(frozen=True)
class StudentInfo:
    classroom_id: str
    student_id: str
    teacher: TeacherSpec
    """With every hyperparameter, defaults included."""
    episodes: int
    tasks_issued: int
    outstanding_tasks: int
    prior_origin: str = ""
    """``""``, ``"uploaded"`` or ``"student:<id>"``."""
    unavailable: str = ""
    """Why the service cannot serve this student (its stored state cannot be read
    back); ``""`` when it can. An unavailable student's counts are 0."""
    assessments: AssessmentPlan | None = None
    """Its assessment plan (classroom teaching), without tasks; None: it takes none."""
    in_pool: bool = False
    """It is an elder of its classroom's pool."""


@dataclass(frozen=True)
class ClassroomInfo:
    spec: ClassroomSpec
    students: tuple[StudentInfo, ...] = ()

    @property
    def classroom_id(self) -> str:
        return self.spec.classroom_id


@dataclass(frozen=True, eq=False)
class IssuedTask:
    """A task issued to a student: its id (to report) and its parameters."""

    task_id: str
    values: np.ndarray


@dataclass(frozen=True)
class ReportAck:
    """The acknowledgement of a report: it is durable once this exists."""

    duplicate: bool
    """The task had been reported before: acknowledged, not applied again."""
    episodes: int
    curriculum_changed: bool
    next: IssuedTask | None = None
    value_request: ValueRequest | None = None
    """Set when the report was *not* applied: it needs the student's values of these
    observations first (send the report again with them; the other fields are then
    the student's unchanged state, no task)."""


@dataclass(frozen=True)
class EpisodeReport:
    """One episode as a client reports it (proto ``EpisodeResult``): the task id it ran,
    its raw return, optionally the task's values (a guard against mixed-up ids), and
    what a teacher that reads more takes from it (``episode``: steps, initial observation,
    success; ``answer``: the values it asked for)."""

    task_id: str
    reward: float
    task: Sequence[float] | None = None
    episode: EpisodeData | None = None
    answer: ValueAnswer | None = None


@dataclass(frozen=True, eq=False)
class ValueRequest:
    """The service's request for the student's value estimates (proto ``ValueRequest``)."""

    request_id: str
    observations: np.ndarray
    """One observation per row (as the reports sent them), oldest first."""


@dataclass(frozen=True, eq=False)
class ValueAnswer:
    """The student's answer to a :class:`ValueRequest`: one value per observation."""

    request_id: str
    values: np.ndarray


@dataclass(frozen=True, eq=False)
class CurriculumView:
    """A student's current curriculum with its most recent episodes."""

    classroom_id: str
    student_id: str
    state: CurriculumState
    recent_tasks: np.ndarray
    """Shape (n, d), oldest first."""
    recent_rewards: np.ndarray
    """Shape (n,), raw returns."""
    tasks_issued: int
    version: int
    """Increases on every refit or curriculum advance."""
    classroom_choice: ClassroomChoice | None = None
    """classroom-again students: the classroom and the elder chosen at the pre-test."""


# -- classroom teaching (Meta-ACL's AGAIN; docs/classroom-teaching.md) ------------------

PRETEST, FINAL = "pretest", "final"
"""The two kinds of assessment: after pre-training, and at the end of training."""


@dataclass(frozen=True, eq=False)
class AssessmentPlan:
    """Which assessments a student takes: the pre-test set (a grid of ``pretest_grid``
    points per dimension) after ``pretrain_episodes``, then a final one."""

    pretest_grid: int
    pretrain_episodes: int
    join_pool: bool = False
    """Join the classroom's pool when the final assessment arrives."""
    kind: str = ""
    """A free label of the student's kind (its body, the toy's rotation)."""
    tasks: np.ndarray | None = None
    """The pre-test tasks (n, d), when asked for (``GetAssessmentPlan``)."""
    taken: tuple[Assessment, ...] = ()
    """The assessments taken so far, when asked for (``GetAssessmentPlan``)."""

    def to_stored(self) -> dict[str, Any]:
        return {
            "pretest_grid": self.pretest_grid,
            "pretrain_episodes": self.pretrain_episodes,
            "join_pool": self.join_pool,
            "kind": self.kind,
        }

    @classmethod
    def from_stored(cls, data: dict[str, Any]) -> AssessmentPlan:
        return cls(
            int(data["pretest_grid"]),
            int(data["pretrain_episodes"]),
            bool(data.get("join_pool", False)),
            str(data.get("kind", "")),
        )


@dataclass(frozen=True, eq=False)
class Assessment:
    """Returns on the pre-test set at an episode count."""

    kind: str
    """:data:`PRETEST` or :data:`FINAL`."""
    episode: int
    returns: np.ndarray

    def same_as(self, other: Assessment) -> bool:
        return (
            self.kind == other.kind
            and self.episode == other.episode
            and np.array_equal(self.returns, other.returns)
        )


@dataclass(frozen=True)
class Neighbour:
    elder: str
    distance: float
    """Euclidean distance between the normalised pre-test profiles."""
    score: float
    """The sum of its normalised final profile, rounded to 2 decimals."""


@dataclass(frozen=True)
class ClassroomChoice:
    """A classroom-again student's frozen classroom and, after the pre-test, its elder."""

    elders: tuple[str, ...]
    excluded: dict[str, str]
    k: int
    pretrain_episodes: int
    pretest_due: bool
    elder: str = ""
    """The chosen elder; ``""`` before the pre-test."""
    pretest_episode: int = 0
    neighbours: tuple[Neighbour, ...] = ()
    """The k nearest admitted elders, nearest first."""


@dataclass(frozen=True)
class AssessmentAck:
    """The acknowledgement of an assessment: it is durable once this exists."""

    duplicate: bool
    choice: ClassroomChoice | None = None
    restart_student: bool = False
    joined_pool: bool = False
    pool_refusal: str = ""
    """Why a final assessment of a ``join_pool`` student did not make it join."""


@dataclass(frozen=True, eq=False)
class PoolMember:
    """One elder of a classroom's pool, as it was when it joined."""

    student_id: str
    kind: str
    position: int
    episodes: int
    """Episodes it had run when it joined."""
    elder: dict[str, Any]
    """Its ``name``, ``pretest`` profile (with its ``pretest_episode``) and ``final``
    profile: in the service read-only arrays, from ``GetPool`` (a client's copy) lists.
    No ``"prior"``: the pool keeps it with the elder and shows its size
    (:attr:`prior_gmms`), so that nothing here reads like a curriculum that is not there."""
    pretest_score: float
    """Sum of its normalised pre-test profile (returns mapped to [0, 1], clipped)."""
    final_score: float
    """Sum of its normalised final profile."""
    prior_gmms: int
    """The number of GMMs of its prior (C_raw), the curriculum it teaches."""

    @property
    def pretest_episode(self) -> int:
        return int(self.elder["pretest_episode"])

"""Proto messages <-> domain objects, both ways (used by the servicer and the client).

Every ``*_from_proto`` raises ``ValueError`` with a message a person understands when a
message is structurally wrong (e.g. a prior whose arrays do not have the declared shape).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from teacher_service.api import teacher_pb2 as pb
from teacher_service.models import (
    DEFAULT_REWARD_RANGE,
    ClassroomInfo,
    ClassroomSpec,
    CurriculumView,
    IssuedTask,
    ReportAck,
    StudentInfo,
    TeacherSpec,
)
from teacher_service.teachers import CurriculumState, GaussianView
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.prior import Prior, PriorGMM
from teacher_service.teachers.task_space import RewardRange, TaskSpace

__all__ = [
    "classroom_from_proto",
    "classroom_spec_from_proto",
    "classroom_to_proto",
    "curriculum_from_proto",
    "curriculum_to_proto",
    "hyperparameters_from_proto",
    "hyperparameters_to_proto",
    "prior_from_proto",
    "prior_to_proto",
    "report_ack_from_proto",
    "student_from_proto",
    "student_to_proto",
    "task_from_proto",
    "task_to_proto",
    "teacher_spec_from_proto",
    "teacher_spec_to_proto",
]


# -- classrooms and students ---------------------------------------------------------------


def classroom_spec_from_proto(request: pb.CreateClassroomRequest) -> ClassroomSpec:
    space = request.task_space
    reward_range = (
        (request.reward_range.low, request.reward_range.high)
        if request.HasField("reward_range")
        else DEFAULT_REWARD_RANGE
    )
    return ClassroomSpec(
        request.classroom_id,
        tuple(space.names),
        tuple(space.low),
        tuple(space.high),
        reward_range,
    )


def _task_space(spec: ClassroomSpec) -> pb.TaskSpace:
    return pb.TaskSpace(names=spec.names, low=spec.low, high=spec.high)


def classroom_to_proto(info: ClassroomInfo) -> pb.Classroom:
    spec = info.spec
    return pb.Classroom(
        classroom_id=spec.classroom_id,
        task_space=_task_space(spec),
        reward_range=pb.RewardRange(low=spec.reward_range[0], high=spec.reward_range[1]),
        students=[student_to_proto(s) for s in info.students],
    )


def classroom_from_proto(message: pb.Classroom) -> ClassroomInfo:
    space = message.task_space
    spec = ClassroomSpec(
        message.classroom_id,
        tuple(space.names),
        tuple(space.low),
        tuple(space.high),
        (message.reward_range.low, message.reward_range.high),
    )
    return ClassroomInfo(spec, tuple(student_from_proto(s) for s in message.students))


def hyperparameters_to_proto(values: dict[str, Any]) -> dict[str, pb.HyperparameterValue]:
    result = {}
    for name, value in values.items():
        if value is None:
            continue
        if isinstance(value, bool):
            result[name] = pb.HyperparameterValue(flag=value)
        elif isinstance(value, int | np.integer):
            result[name] = pb.HyperparameterValue(integer=int(value))
        elif isinstance(value, float | np.floating):
            result[name] = pb.HyperparameterValue(number=float(value))
        elif isinstance(value, list | tuple | np.ndarray):
            vector = pb.DoubleList(values=[float(x) for x in value])
            result[name] = pb.HyperparameterValue(vector=vector)
        elif isinstance(value, str):
            result[name] = pb.HyperparameterValue(text=value)
        else:
            raise ValueError(f"hyperparameter {name!r} has an unsupported value {value!r}")
    return result


def hyperparameters_from_proto(values: Any) -> dict[str, Any]:
    result: dict[str, Any] = {}
    for name, value in values.items():
        kind = value.WhichOneof("kind")
        if kind is None:
            raise ValueError(f"hyperparameter {name!r} has no value")
        if kind == "vector":
            result[name] = list(value.vector.values)
        else:
            result[name] = getattr(value, kind)
    return result


def teacher_spec_to_proto(spec: TeacherSpec) -> pb.TeacherSpec:
    return pb.TeacherSpec(
        algorithm=spec.algorithm,
        seed=spec.seed,
        hyperparameters=hyperparameters_to_proto(spec.hyperparameters),
    )


def teacher_spec_from_proto(message: pb.TeacherSpec) -> TeacherSpec:
    return TeacherSpec(
        message.algorithm, int(message.seed), hyperparameters_from_proto(message.hyperparameters)
    )


def student_to_proto(info: StudentInfo) -> pb.Student:
    return pb.Student(
        classroom_id=info.classroom_id,
        student_id=info.student_id,
        teacher=teacher_spec_to_proto(info.teacher),
        episodes=info.episodes,
        tasks_issued=info.tasks_issued,
        outstanding_tasks=info.outstanding_tasks,
        prior_origin=info.prior_origin,
        unavailable=info.unavailable,
    )


def student_from_proto(message: pb.Student) -> StudentInfo:
    return StudentInfo(
        message.classroom_id,
        message.student_id,
        teacher_spec_from_proto(message.teacher),
        int(message.episodes),
        int(message.tasks_issued),
        int(message.outstanding_tasks),
        message.prior_origin,
        message.unavailable,
    )


# -- priors ----------------------------------------------------------------------------------


def prior_to_proto(prior: Prior) -> pb.Prior:
    return pb.Prior(
        task_space=pb.TaskSpace(low=prior.space.low.tolist(), high=prior.space.high.tolist()),
        reward_range=pb.RewardRange(low=prior.reward_range.low, high=prior.reward_range.high),
        episodes=prior.episodes,
        gmms=[
            pb.PriorGMM(
                episode=g.episode,
                reward_mean=g.reward_mean,
                weights=g.mixture.weights.ravel().tolist(),
                means=g.mixture.means.ravel().tolist(),
                covariances=g.mixture.covariances.ravel().tolist(),
            )
            for g in prior.gmms
        ],
    )


def prior_from_proto(message: pb.Prior) -> Prior:
    """A prior message as a :class:`Prior` (shapes checked here, the rest by ``Prior``)."""
    dim = len(message.task_space.low)
    if dim == 0:
        raise ValueError("prior has no task space (task_space.low is empty)")
    width = dim + 1  # task dimensions + the ALP coordinate
    gmms = []
    for t, g in enumerate(message.gmms):
        k = len(g.weights)
        if k == 0:
            raise ValueError(f"prior GMM {t} has no Gaussians (weights is empty)")
        if len(g.means) != k * width or len(g.covariances) != k * width * width:
            raise ValueError(
                f"prior GMM {t}: {k} weights need {k * width} means and "
                f"{k * width * width} covariance values (task dims {dim} + ALP), got "
                f"{len(g.means)} and {len(g.covariances)}"
            )
        values = [*g.weights, *g.means, *g.covariances, g.reward_mean]
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"prior GMM {t} holds non-finite numbers")
        mixture = ALPMixture(
            np.array(g.weights, dtype=np.float64),
            np.array(g.means, dtype=np.float64).reshape(k, width),
            np.array(g.covariances, dtype=np.float64).reshape(k, width, width),
        )
        gmms.append(PriorGMM(int(g.episode), mixture, float(g.reward_mean)))
    space = TaskSpace.from_bounds(list(message.task_space.low), list(message.task_space.high))
    reward_range = RewardRange.from_pair((message.reward_range.low, message.reward_range.high))
    return Prior(space, reward_range, tuple(gmms), int(message.episodes))


# -- tasks and reports ---------------------------------------------------------------------


def task_to_proto(task: IssuedTask) -> pb.Task:
    return pb.Task(task_id=task.task_id, values=task.values.tolist())


def task_from_proto(message: pb.Task) -> IssuedTask:
    return IssuedTask(message.task_id, np.array(message.values, dtype=np.float64))


def report_ack_from_proto(message: pb.ReportEpisodeResponse) -> ReportAck:
    nxt = task_from_proto(message.next) if message.HasField("next") else None
    return ReportAck(message.duplicate, int(message.episodes), message.curriculum_changed, nxt)


# -- curriculum ----------------------------------------------------------------------------


def curriculum_to_proto(view: CurriculumView) -> pb.CurriculumState:
    state = view.state
    message = pb.CurriculumState(
        classroom_id=view.classroom_id,
        student_id=view.student_id,
        algorithm=state.algorithm,
        episodes=state.episodes,
        fit_count=state.fit_count,
        random_ratio=state.random_ratio,
        gaussians=[
            pb.Gaussian(
                weight=g.weight,
                mean=g.mean,
                covariance=[x for row in g.covariance for x in row],
                alp=g.alp,
                source=g.source,
            )
            for g in state.gaussians
        ],
        extra=state.extra,
        recent=[
            pb.RecentEpisode(task=task.tolist(), reward=float(reward))
            for task, reward in zip(view.recent_tasks, view.recent_rewards, strict=True)
        ],
        tasks_issued=view.tasks_issued,
        version=view.version,
    )
    if state.in_index is not None:
        message.in_index = state.in_index
    if state.in_length is not None:
        message.in_length = state.in_length
    return message


def curriculum_from_proto(message: pb.CurriculumState) -> CurriculumView:
    gaussians = []
    for g in message.gaussians:
        d = len(g.mean)
        cov = np.asarray(g.covariance, dtype=np.float64).reshape(d, d)
        gaussians.append(
            GaussianView(
                weight=g.weight,
                mean=tuple(g.mean),
                covariance=tuple(tuple(row) for row in cov.tolist()),
                alp=g.alp,
                source=g.source,
            )
        )
    state = CurriculumState(
        algorithm=message.algorithm,
        episodes=int(message.episodes),
        fit_count=int(message.fit_count),
        random_ratio=message.random_ratio,
        gaussians=tuple(gaussians),
        in_index=message.in_index if message.HasField("in_index") else None,
        in_length=message.in_length if message.HasField("in_length") else None,
        extra=dict(message.extra),
    )
    dim = len(message.recent[0].task) if message.recent else 0
    return CurriculumView(
        message.classroom_id,
        message.student_id,
        state,
        np.array([list(e.task) for e in message.recent], dtype=np.float64).reshape(
            len(message.recent), dim
        ),
        np.array([e.reward for e in message.recent], dtype=np.float64),
        int(message.tasks_issued),
        int(message.version),
    )

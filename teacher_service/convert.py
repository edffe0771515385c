"""Proto messages <-> domain objects, both ways (used by the servicer and the client).

Every ``*_from_proto`` raises ``ValueError`` with a message a person understands when a
message is structurally wrong (e.g. a prior whose arrays do not have the declared shape).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from teacher_service.api import teacher_pb2 as pb
from teacher_service.errors import shown
from teacher_service.models import (
    DEFAULT_REWARD_RANGE,
    FINAL,
    PRETEST,
    Assessment,
    AssessmentAck,
    AssessmentPlan,
    ClassroomChoice,
    ClassroomInfo,
    ClassroomSpec,
    CurriculumView,
    IssuedTask,
    Neighbour,
    PoolMember,
    ReportAck,
    StudentInfo,
    TeacherSpec,
    ValueAnswer,
    ValueRequest,
)
from teacher_service.teachers import CurriculumState, GaussianView
from teacher_service.teachers.base import EpisodeData
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.prior import Prior, PriorGMM
from teacher_service.teachers.task_space import RewardRange, TaskSpace

__all__ = [
    "assessment_ack_from_proto",
    "assessment_ack_to_proto",
    "assessment_from_proto",
    "assessment_to_proto",
    "choice_from_proto",
    "choice_to_proto",
    "classroom_from_proto",
    "classroom_spec_from_proto",
    "classroom_to_proto",
    "curriculum_from_proto",
    "curriculum_to_proto",
    "episode_from_proto",
    "hyperparameters_from_proto",
    "hyperparameters_to_proto",
    "plan_from_proto",
    "plan_to_proto",
    "pool_member_from_proto",
    "pool_member_to_proto",
    "prior_from_proto",
    "prior_to_proto",
    "report_ack_from_proto",
    "student_from_proto",
    "student_to_proto",
    "task_from_proto",
    "task_to_proto",
    "teacher_spec_from_proto",
    "teacher_spec_to_proto",
    "value_request_from_proto",
    "value_request_to_proto",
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
            raise ValueError(f"hyperparameter {shown(name)} has no value")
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
        assessments=None if info.assessments is None else plan_to_proto(info.assessments),
        in_pool=info.in_pool,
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
        plan_from_proto(message.assessments) if message.HasField("assessments") else None,
        message.in_pool,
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
    request = None
    if message.HasField("value_request"):
        request = value_request_from_proto(message.value_request)
    return ReportAck(
        message.duplicate, int(message.episodes), message.curriculum_changed, nxt, request
    )


def episode_from_proto(
    result: pb.EpisodeResult,
) -> tuple[EpisodeData | None, ValueAnswer | None]:
    """A result's episode data and value answer (read only by a teacher that
    ``needs_values``; the success by one that ``reads_success``); (None, None) for a
    plain report, the most common, which carries none of them."""
    if not (result.steps or result.initial_observation or result.HasField("success")):
        if not result.HasField("values"):
            return None, None
    observation = None
    if result.initial_observation:
        observation = np.array(result.initial_observation, dtype=np.float64)
    answer = None
    if result.HasField("values"):
        values = np.array(result.values.values, dtype=np.float64)
        answer = ValueAnswer(result.values.request_id, values)
    success = result.success if result.HasField("success") else None
    return EpisodeData(int(result.steps), observation, success=success), answer


def value_request_to_proto(request: ValueRequest) -> pb.ValueRequest:
    rows = np.asarray(request.observations, dtype=np.float64)
    count, size = (rows.shape[0], rows.shape[1]) if rows.ndim == 2 else (0, 0)
    return pb.ValueRequest(
        request_id=request.request_id,
        count=count,
        observation_size=size,
        observations=rows.ravel().tolist(),
    )


def value_request_from_proto(message: pb.ValueRequest) -> ValueRequest:
    count, size = int(message.count), int(message.observation_size)
    values = np.array(message.observations, dtype=np.float64)
    if values.size != count * size:
        raise ValueError(
            f"a value request of {count} x {size} observations holds {values.size} values"
        )
    return ValueRequest(message.request_id, values.reshape(count, size))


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
    if view.classroom_choice is not None:
        message.classroom_choice.CopyFrom(choice_to_proto(view.classroom_choice))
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
        choice_from_proto(message.classroom_choice)
        if message.HasField("classroom_choice")
        else None,
    )


# -- classroom teaching ----------------------------------------------------------------------

_KINDS = {PRETEST: pb.PRETEST, FINAL: pb.FINAL}


def plan_to_proto(plan: AssessmentPlan) -> pb.AssessmentPlan:
    message = pb.AssessmentPlan(
        pretest_grid=plan.pretest_grid,
        pretrain_episodes=plan.pretrain_episodes,
        join_pool=plan.join_pool,
        kind=plan.kind,
        taken=[assessment_to_proto(a) for a in plan.taken],
    )
    if plan.tasks is not None:
        message.tasks.extend(plan.tasks.ravel().tolist())
        message.task_count = len(plan.tasks)
    return message


def plan_from_proto(message: pb.AssessmentPlan) -> AssessmentPlan:
    tasks = None
    if message.task_count:
        if len(message.tasks) % message.task_count:
            raise ValueError(
                f"the plan's {len(message.tasks)} task values are not {message.task_count} rows"
            )
        tasks = np.array(message.tasks, dtype=np.float64).reshape(message.task_count, -1)
    return AssessmentPlan(
        int(message.pretest_grid),
        int(message.pretrain_episodes),
        message.join_pool,
        message.kind,
        tasks,
        tuple(assessment_from_proto(a) for a in message.taken),
    )


def assessment_to_proto(assessment: Assessment) -> pb.Assessment:
    return pb.Assessment(
        kind=_KINDS[assessment.kind],
        episode=assessment.episode,
        returns=np.asarray(assessment.returns, dtype=np.float64).tolist(),
    )


def assessment_from_proto(message: pb.Assessment) -> Assessment:
    names = {code: name for name, code in _KINDS.items()}
    if message.kind not in names:
        raise ValueError(
            f"an assessment needs its kind, PRETEST or FINAL (got {message.kind}, "
            f"{pb.AssessmentKind.Name(message.kind) if message.kind == 0 else 'unknown'})"
        )
    return Assessment(
        names[message.kind], int(message.episode), np.array(message.returns, dtype=np.float64)
    )


def choice_to_proto(choice: ClassroomChoice) -> pb.ClassroomChoice:
    return pb.ClassroomChoice(
        elders=list(choice.elders),
        excluded=dict(choice.excluded),
        k=choice.k,
        pretrain_episodes=choice.pretrain_episodes,
        pretest_due=choice.pretest_due,
        elder=choice.elder,
        pretest_episode=choice.pretest_episode,
        neighbours=[
            pb.Neighbour(elder=n.elder, distance=n.distance, score=n.score)
            for n in choice.neighbours
        ],
    )


def choice_from_proto(message: pb.ClassroomChoice) -> ClassroomChoice:
    return ClassroomChoice(
        elders=tuple(message.elders),
        excluded=dict(message.excluded),
        k=int(message.k),
        pretrain_episodes=int(message.pretrain_episodes),
        pretest_due=message.pretest_due,
        elder=message.elder,
        pretest_episode=int(message.pretest_episode),
        neighbours=tuple(Neighbour(n.elder, n.distance, n.score) for n in message.neighbours),
    )


def assessment_ack_to_proto(ack: AssessmentAck) -> pb.ReportAssessmentResponse:
    message = pb.ReportAssessmentResponse(
        duplicate=ack.duplicate,
        restart_student=ack.restart_student,
        joined_pool=ack.joined_pool,
        pool_refusal=ack.pool_refusal,
    )
    if ack.choice is not None:
        message.choice.CopyFrom(choice_to_proto(ack.choice))
    return message


def assessment_ack_from_proto(message: pb.ReportAssessmentResponse) -> AssessmentAck:
    choice = choice_from_proto(message.choice) if message.HasField("choice") else None
    return AssessmentAck(
        message.duplicate,
        choice,
        message.restart_student,
        message.joined_pool,
        message.pool_refusal,
    )


def pool_member_to_proto(member: PoolMember) -> pb.PoolMember:
    return pb.PoolMember(
        student_id=member.student_id,
        kind=member.kind,
        pretest_episode=member.pretest_episode,
        pretest_score=member.pretest_score,
        final_score=member.final_score,
        episodes=member.episodes,
        prior_gmms=member.prior_gmms,
        position=member.position,
        pretest=list(member.elder["pretest"]),
        final=list(member.elder["final"]),
    )


def pool_member_from_proto(message: pb.PoolMember) -> PoolMember:
    """A pool member as a client sees it: ``elder`` holds the profiles and the pre-test
    episode, and no ``"prior"``: the wire carries only its number of GMMs, which is
    ``prior_gmms`` (a placeholder prior would read like data)."""
    elder = {
        "name": message.student_id,
        "pretest": list(message.pretest),
        "final": list(message.final),
        "pretest_episode": int(message.pretest_episode),
    }
    return PoolMember(
        message.student_id,
        message.kind,
        int(message.position),
        int(message.episodes),
        elder,
        message.pretest_score,
        message.final_score,
        int(message.prior_gmms),
    )

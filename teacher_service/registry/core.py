"""The registry: every classroom and student of one service, owned by its event loop.

Classrooms and students are created, listed and deleted here (each change acknowledged
once committed), and every request finds its student here: loaded already, or loaded
now (:mod:`.loading`). Episodes go on to :mod:`.episodes`.

Concurrency: every method is a coroutine of one asyncio event loop (the gRPC server's)
and nothing else touches the registry, so no thread locks are needed. A student's
requests take its turn (FIFO); changes to the set of classrooms and students take the
catalogue's turn, which the episode path never needs. Only blocking work leaves the
loop: student restores (:class:`.Loader`'s thread), refits and snapshot encoding (the
``blocking`` thread pool, and the refit processes behind it), building a
classroom-again student's teacher over its pool, the heavy part of an assessment (the
same pool), and the commits (the store's writer thread).
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from teacher_service.errors import (
    AlreadyExistsError,
    DataLossError,
    FailedPreconditionError,
    NotFoundError,
    ResourceExhaustedError,
)
from teacher_service.models import (
    Assessment,
    AssessmentAck,
    AssessmentPlan,
    ClassroomInfo,
    ClassroomSpec,
    CurriculumView,
    EpisodeReport,
    IssuedTask,
    PoolMember,
    ReportAck,
    StudentInfo,
    TeacherSpec,
    ValueAnswer,
)
from teacher_service.registry import collector
from teacher_service.registry.assessments import Assessments, plan_with_tasks
from teacher_service.registry.durability import Durability
from teacher_service.registry.episodes import Episodes
from teacher_service.registry.limits import Limits
from teacher_service.registry.loading import Loader, restore
from teacher_service.registry.offload import RefitPool
from teacher_service.registry.pool import Pools, PoolSelection
from teacher_service.registry.store import Store, StudentRow
from teacher_service.registry.student import Student, new_teacher
from teacher_service.registry.validation import (
    check_id,
    check_seed,
    checked_classroom,
    checked_kinds,
    checked_plan,
)
from teacher_service.teachers import needs_classroom, needs_prior, teacher_hyperparameters
from teacher_service.teachers.base import EpisodeData
from teacher_service.teachers.classroom import FrozenPool, StoredPrior
from teacher_service.teachers.prior import Prior
from teacher_service.threads import name_os_thread

__all__ = ["BLOCKING_THREADS", "LoadStatus", "Registry", "Watch"]

BLOCKING_THREADS = 32
"""Threads for refits and snapshot encoding (each refit thread may just wait for a
refit worker process)."""


@dataclass(frozen=True)
class LoadStatus:
    """How far the (lazy) loading of stored students has come."""

    loaded: int
    unloaded: int
    """Stored students not restored yet (they load on first use or by preload)."""
    failed: dict[tuple[str, str], str]
    """(classroom id, student id) -> why its latest restore failed."""


@dataclass(frozen=True)
class Watch:
    """A WatchCurriculum subscription: the current view, then ``changes`` (None: the
    student went away); call :meth:`cancel` when done."""

    view: CurriculumView
    changes: asyncio.Queue[CurriculumView | None]
    student: Student
    token: object

    def cancel(self) -> None:
        self.student.watchers.remove(self.token)


class Registry:
    """Every classroom and student of one service, backed by one :class:`Store`."""

    def __init__(
        self,
        store: Store,
        limits: Limits | None = None,
        refit_pool: RefitPool | None = None,
    ) -> None:
        """Read the catalogue (classrooms, student rows) from ``store``; students are
        restored on first use or by :meth:`preload`. Create it anywhere; use it only
        from the one event loop that serves it."""
        self.store = store
        self.limits = limits or Limits()
        self.refit_pool = refit_pool
        self.durability = Durability(store)
        self._blocking = ThreadPoolExecutor(
            BLOCKING_THREADS, thread_name_prefix="teacher-block", initializer=name_os_thread
        )
        self.episodes = Episodes(self.durability, self.limits, self._blocking)
        self._catalogue = asyncio.Lock()
        self._classrooms: dict[str, ClassroomSpec] = {}
        self._students: dict[str, dict[str, Student]] = {}
        for classroom_id, spec in store.classrooms():
            self._classrooms[classroom_id] = ClassroomSpec(
                classroom_id,
                tuple(spec["names"]),
                tuple(spec["low"]),
                tuple(spec["high"]),
                (spec["reward_range"][0], spec["reward_range"][1]),
            )
            self._students[classroom_id] = {}
        ranges = {cid: spec.reward_range for cid, spec in self._classrooms.items()}
        # Each pool row and each pool version is read once here, however many students
        # froze it; their rows refer to a version (issue 26).
        with collector.paused():
            self.pools = Pools(store.pool(), ranges, store.pool_versions())
            rows = store.students(self.pools.frozen)
        self.assessments = Assessments(self.episodes, self.pools)
        self._next_key = store.next_student_key()
        self.loader = Loader(store, rows, self._restore, self._install)
        self._gc_frozen = collector.freeze_loaded(self.pools.size())
        """A large pool's objects are kept out of full garbage collections (they held
        the loop 0.35 s for 10,000 elders; :mod:`.collector`)."""

    # -- loading ---------------------------------------------------------------------

    def _restore(self, row: StudentRow) -> Student:  # on the loader's thread
        classroom = self._classrooms[row.classroom_id]
        return restore(self.store, row, classroom, self.limits, self._fitter)

    def _install(self, student: Student) -> None:
        student.in_pool = self.pools.has(student.classroom.classroom_id, student.student_id)
        self._students[student.classroom.classroom_id][student.student_id] = student

    @property
    def _fitter(self) -> Any:
        return None if self.refit_pool is None else self.refit_pool.fit

    async def preload(self, stop_on_error: bool = True) -> int:
        """Load every student not loaded yet (in the order they were added); how many.

        A served registry runs this in the background; a request for a student it has
        not reached loads that one first. A student whose stored state cannot be read
        back raises :class:`DataLossError` (with ``stop_on_error``) or is marked
        unavailable (one log line) and skipped: it is listed as unavailable, every
        request for it fails with DATA_LOSS and the reason, the others are served.
        """
        return await self.loader.preload(stop_on_error)

    def load_status(self) -> LoadStatus:
        loaded = sum(len(students) for students in self._students.values())
        return LoadStatus(loaded, len(self.loader.unloaded), dict(self.loader.failures))

    # -- classrooms --------------------------------------------------------------------

    async def create_classroom(self, spec: ClassroomSpec) -> ClassroomInfo:
        self.durability.check_usable()
        spec = checked_classroom(spec, self.limits.max_dimensions)
        async with self._catalogue:
            if spec.classroom_id in self._classrooms:
                raise AlreadyExistsError(f"classroom {spec.classroom_id!r} already exists")
            stored = {
                "names": list(spec.names),
                "low": list(spec.low),
                "high": list(spec.high),
                "reward_range": list(spec.reward_range),
            }
            write = self.durability.queue([Store.op_put_classroom(spec.classroom_id, stored)])
            await self.durability.committed(write)
            self._classrooms[spec.classroom_id] = spec
            self._students[spec.classroom_id] = {}
        return ClassroomInfo(spec)

    async def get_classroom(self, classroom_id: str) -> ClassroomInfo:
        """The classroom and its students, in the order they were added; a student
        whose stored state cannot be read back is listed with ``unavailable`` set."""
        spec = self._classroom(classroom_id)
        for ids in self.loader.in_classroom(classroom_id):
            try:
                await self.loader.load(ids)
            except DataLossError:
                pass  # listed below as unavailable
        infos: list[tuple[int, StudentInfo]] = []
        for student in list(self._students.get(classroom_id, {}).values()):
            async with student.turn:
                infos.append((student.key, student.info()))
        infos.extend(self.loader.unavailable(classroom_id))
        infos.sort(key=lambda keyed: keyed[0])
        return ClassroomInfo(spec, tuple(info for _, info in infos))

    async def list_classrooms(self) -> list[ClassroomInfo]:
        result = []
        for classroom_id in sorted(self._classrooms):
            try:
                result.append(await self.get_classroom(classroom_id))
            except NotFoundError:  # deleted meanwhile
                continue
        return result

    async def delete_classroom(self, classroom_id: str) -> None:
        self.durability.check_usable()
        async with self._catalogue:
            self._classroom(classroom_id)
            students = self._students.pop(classroom_id)
            del self._classrooms[classroom_id]
            self.loader.forget_classroom(classroom_id)
            for student in students.values():
                # In its turn: a report being applied now logs its events before these.
                async with student.turn:
                    student.deleted = True
                    student.watchers.close()
            # After the turns: a join whose elder was being frozen off the loop has
            # finished (in its turn), and no student of this classroom can join again.
            self.pools.forget(classroom_id)
            write = self.durability.queue(Store.ops_delete_classroom(classroom_id))
            await self.durability.committed(write)

    # -- students ------------------------------------------------------------------------

    async def add_student(
        self,
        classroom_id: str,
        student_id: str,
        spec: TeacherSpec,
        prior: Prior | None = None,
        prior_from: str | None = None,
        from_pool: Sequence[str] | None = None,
        assessments: AssessmentPlan | None = None,
    ) -> StudentInfo:
        """Add a student; its prior is ``prior`` (uploaded), ``prior_from``'s export, or
        (classroom-again) the classroom's pool, restricted to the kinds ``from_pool``
        names (all when empty or None: a classroom-again student needs no other prior
        source, so leaving it out means the whole pool); ``assessments``: the
        assessments it takes."""
        self.durability.check_usable()
        check_id("student", student_id)
        classroom = self._classroom(classroom_id)
        check_seed(spec)
        given = [x is not None for x in (prior, prior_from, from_pool)]
        if sum(given) > 1:
            raise ValueError(
                "give one prior source: an uploaded prior, a student to take it from, or "
                "the classroom's pool"
            )
        if needs_classroom(spec.algorithm) and (prior is not None or prior_from is not None):
            raise ValueError(
                f"teacher {spec.algorithm!r} chooses its prior among the classroom's "
                "elders: give it no prior source (the whole pool) or the pool's kinds "
                "(PriorSource.classroom), not an uploaded prior or another student's"
            )
        origin = ""
        stored_prior: StoredPrior | None = prior
        if prior_from is not None:
            stored_prior = prior = await self._prior_of(classroom_id, prior_from)
            origin = f"student:{prior_from}"
        elif prior is not None:
            origin = "uploaded"
        if needs_prior(spec.algorithm) and prior is None:
            raise ValueError(
                f"teacher {spec.algorithm!r} needs a prior: take it from another student of "
                "the classroom (from_student) or upload one"
            )
        plan = assessments
        selection: PoolSelection | None = None
        if needs_classroom(spec.algorithm):
            kinds = () if from_pool is None else checked_kinds(from_pool)
            grid, pretrain = self._classroom_pretest(spec)
            # The pool first: a plan copied from the elders' but no hyperparameters is the
            # likely mistake, and the pool's refusal names the elders' values to set.
            selection = self.pools.select(classroom_id, kinds, grid, pretrain, classroom.dim)
            stored_prior = FrozenPool(selection.kinds, selection.elders)
            plan = self._classroom_plan(grid, pretrain, assessments)
            names = ",".join(sorted(set(kinds)))
            origin = f"classroom:{names}" if names else "classroom"
        elif from_pool is not None:
            raise ValueError(
                f"only classroom teachers take the classroom's pool as prior source, not "
                f"{spec.algorithm!r}"
            )
        if plan is not None:
            checked_plan(plan, classroom, self.limits.max_message_bytes)
        if selection is None:
            teacher = new_teacher(classroom, spec, stored_prior, self._fitter)
        else:
            # It reads every elder it froze (checks, admission, fingerprint): 50 s for
            # 10,000 elders once, on the loop (issue 26); now milliseconds, and off it.
            teacher = await asyncio.get_running_loop().run_in_executor(
                self._blocking, new_teacher, classroom, spec, stored_prior, self._fitter
            )
        if plan is not None and plan.join_pool:
            try:
                teacher.export_prior()
            except ValueError as error:
                raise ValueError(f"join_pool: {error}") from None
        async with self._catalogue:
            if self._classrooms.get(classroom_id) is not classroom:  # or deleted, and new
                raise NotFoundError(f"classroom {classroom_id!r} was deleted")
            if (
                student_id in self._students[classroom_id]
                or (classroom_id, student_id) in self.loader
            ):
                raise AlreadyExistsError(
                    f"student {student_id!r} already exists in classroom {classroom_id!r}"
                )
            if self.load_status().loaded + len(self.loader.unloaded) >= self.limits.max_students:
                raise ResourceExhaustedError(
                    f"the service holds its maximum of {self.limits.max_students} students"
                )
            key = self._next_key
            stored = {
                "algorithm": spec.algorithm,
                "seed": spec.seed,
                "hyperparameters": spec.hyperparameters,
                "prior_origin": origin,
                **({} if plan is None else {"assessments": plan.to_stored()}),
            }
            ops = []
            version = None
            if selection is not None:
                # Students that froze the same elders share one stored version.
                version = self.pools.version_of(classroom_id, selection.positions)
                if version is None:
                    number = self.pools.next_version(classroom_id)
                    ops.append(Store.op_put_pool_version(classroom_id, number, selection.positions))
                    stored_prior = FrozenPool(selection.kinds, selection.elders, number)
                else:
                    stored_prior = self.pools.frozen(classroom_id, version, selection.kinds)
            row = StudentRow(key, classroom_id, student_id, stored, stored_prior)
            ops.extend(Store.ops_put_student(row))
            await self.durability.committed(self.durability.queue(ops))
            if selection is not None and version is None:
                assert isinstance(stored_prior, FrozenPool) and stored_prior.version is not None
                self.pools.remember(classroom_id, stored_prior.version, selection)
            self._next_key += 1
            student = Student(
                key,
                classroom,
                student_id,
                spec,
                origin,
                teacher,
                self.limits.recent_kept,
                stored_prior,
            )
            student.max_outstanding = self.limits.max_outstanding_tasks
            student.plan = plan
            self._students[classroom_id][student_id] = student
            return student.info()

    @staticmethod
    def _classroom_pretest(spec: TeacherSpec) -> tuple[int, int]:
        """A classroom-again student's ``pretest_grid`` and ``pretrain_episodes``: its
        hyperparameters (defaults included) set its pre-test, not an AssessmentPlan."""
        values = {**teacher_hyperparameters(spec.algorithm), **spec.hyperparameters}
        return int(values["pretest_grid"]), int(values["pretrain_episodes"])

    @staticmethod
    def _classroom_plan(grid: int, pretrain: int, given: AssessmentPlan | None) -> AssessmentPlan:
        """A classroom-again student's plan: its hyperparameters' pre-test, the given label
        and join_pool (a given grid or pre-training length must agree with them). Called
        once the pool has accepted ``grid`` and ``pretrain``, so they are the elders'."""
        if given is not None:
            for name, ours, theirs in (
                ("pretest_grid", grid, given.pretest_grid),
                ("pretrain_episodes", pretrain, given.pretrain_episodes),
            ):
                if theirs and theirs != ours:
                    raise ValueError(
                        f"the assessment plan's {name} ({theirs}) differs from the "
                        f"student's hyperparameter {name} ({ours}), which sets a "
                        "classroom-again student's pre-test (and agrees with its elders'): "
                        f"leave the plan's {name} 0 or set it to {ours}"
                    )
        join = given is not None and given.join_pool
        return AssessmentPlan(grid, pretrain, join, "" if given is None else given.kind)

    async def _prior_of(self, classroom_id: str, student_id: str) -> Prior:
        source = await self.student(classroom_id, student_id)
        async with source.turn:
            try:
                prior = source.teacher.export_prior()
            except ValueError as error:
                raise FailedPreconditionError(
                    f"student {student_id!r} has no prior to give: {error}"
                ) from None
        if not prior.gmms:
            raise FailedPreconditionError(
                f"student {student_id!r} has fitted no GMM yet ({source.teacher.episodes} "
                "episodes); its prior would be empty"
            )
        return prior

    async def get_student(self, classroom_id: str, student_id: str) -> StudentInfo:
        """The student's info; one that cannot be restored has ``unavailable`` set."""
        try:
            student = await self.student(classroom_id, student_id)
        except DataLossError:
            info = self.loader.unavailable_info((classroom_id, student_id))
            if info is None:
                raise
            return info
        async with student.turn:
            return student.info()

    # -- tasks and episodes ------------------------------------------------------------

    async def sample_task(
        self, classroom_id: str, student_id: str, request_id: str = ""
    ) -> IssuedTask:
        """Issue a task (see :meth:`Episodes.sample_task`)."""
        self.durability.check_usable()
        if request_id:
            check_id("request", request_id)
        student = self._loaded(classroom_id, student_id) or await self.student(
            classroom_id, student_id
        )
        return await self.episodes.sample_task(student, request_id)

    async def report_episode(
        self,
        classroom_id: str,
        student_id: str,
        task_id: str,
        reward: float,
        task: Sequence[float] | None = None,
        next_task: bool = False,
        episode: EpisodeData | None = None,
        answer: ValueAnswer | None = None,
    ) -> ReportAck:
        """Apply one episode, once per task id (see :meth:`Episodes.report_episode`);
        ``episode`` and ``answer``: the episode data and value answer that a teacher which
        ``needs_values`` reads."""
        self.durability.check_usable()
        student = self._loaded(classroom_id, student_id) or await self.student(
            classroom_id, student_id
        )
        return await self.episodes.report_episode(
            student, task_id, reward, task, next_task, episode, answer
        )

    async def report_episodes(
        self,
        classroom_id: str,
        student_id: str,
        reports: Sequence[EpisodeReport],
        next_task: bool = False,
        reissue: bool = False,
    ) -> list[ReportAck]:
        """Apply several episodes of one student in their order, in one durable write
        (see :meth:`Episodes.report_episodes`): one ack per report applied."""
        self.durability.check_usable()
        student = self._loaded(classroom_id, student_id) or await self.student(
            classroom_id, student_id
        )
        return await self.episodes.report_episodes(student, reports, next_task, reissue)

    def check_student(self, classroom_id: str, student_id: str) -> None:
        """Raise as a request for this student would if it does not exist (or the
        service cannot serve); loads nothing (the start of an episode stream)."""
        self.durability.check_usable()
        self._classroom(classroom_id)
        if self._loaded(classroom_id, student_id) is None:
            if (classroom_id, student_id) not in self.loader:
                raise self._no_student(classroom_id, student_id)

    # -- classroom teaching ----------------------------------------------------------------

    async def assessment_plan(self, classroom_id: str, student_id: str) -> AssessmentPlan:
        """The student's plan with its pre-test tasks and the assessments taken."""
        student = await self.student(classroom_id, student_id)
        async with student.turn:
            return plan_with_tasks(student)

    async def report_assessment(
        self, classroom_id: str, student_id: str, assessment: Assessment
    ) -> AssessmentAck:
        """Record an assessment (see :class:`.assessments.Assessments`)."""
        self.durability.check_usable()
        student = await self.student(classroom_id, student_id)
        return await self.assessments.report(student, assessment)

    async def add_to_pool(self, classroom_id: str, student_id: str) -> PoolMember:
        self.durability.check_usable()
        student = await self.student(classroom_id, student_id)
        return await self.assessments.add_to_pool(student)

    def pool(self, classroom_id: str) -> list[PoolMember]:
        """The classroom's elders, in the order they joined."""
        self._classroom(classroom_id)
        return self.pools.members(classroom_id)

    # -- curriculum ----------------------------------------------------------------------

    async def curriculum(
        self, classroom_id: str, student_id: str, recent_limit: int = 0
    ) -> CurriculumView:
        student = await self.student(classroom_id, student_id)
        async with student.turn:
            return student.view(recent_limit, self.limits.recent_kept)

    async def export_prior(self, classroom_id: str, student_id: str) -> Prior:
        student = await self.student(classroom_id, student_id)
        async with student.turn:
            try:
                return student.teacher.export_prior()
            except ValueError as error:
                raise FailedPreconditionError(str(error)) from None

    async def watch(self, classroom_id: str, student_id: str, recent_limit: int) -> Watch:
        """The current curriculum, then a view on every later refit or advance."""
        student = await self.student(classroom_id, student_id)
        async with student.turn:
            self.episodes.check_alive(student)
            token, changes = student.watchers.add(recent_limit)
            view = student.view(recent_limit, self.limits.recent_kept)
        return Watch(view, changes, student, token)

    # -- life cycle ----------------------------------------------------------------------

    @property
    def failed(self) -> str | None:
        """Why the registry stopped accepting writes (a store failure), or None."""
        return self.durability.failed

    async def close(self) -> None:
        """Refuse new work, wake watchers, commit what is queued and close the store."""
        self.durability.closing = True
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self.loader.close)
        for students in list(self._students.values()):
            for student in list(students.values()):
                # A change being applied now (a refit, say) finishes and queues its
                # events first; requests still waiting for the turn are refused.
                async with student.turn:
                    student.watchers.close()
        await loop.run_in_executor(None, self._blocking.shutdown, True)
        self.store.hand_over(loop)  # what this iteration queued commits before the close
        await loop.run_in_executor(None, self.store.close)
        if self.refit_pool is not None:
            await loop.run_in_executor(None, self.refit_pool.close)
        collector.unfreeze(self._gc_frozen)
        self._gc_frozen = False

    # -- lookups ---------------------------------------------------------------------------

    def _classroom(self, classroom_id: str) -> ClassroomSpec:
        try:
            return self._classrooms[classroom_id]
        except (KeyError, TypeError):
            check_id("classroom", classroom_id)  # a malformed id is a bad request
            raise NotFoundError(f"no classroom {classroom_id!r}") from None

    def _loaded(self, classroom_id: str, student_id: str) -> Student | None:
        """The student if it is loaded (the common case, no coroutine needed)."""
        try:
            return self._students[classroom_id][student_id]
        except (KeyError, TypeError):
            return None

    async def student(self, classroom_id: str, student_id: str) -> Student:
        """The student, restored from the store first if it is not loaded yet."""
        self._classroom(classroom_id)
        student = self._loaded(classroom_id, student_id)
        if student is not None:
            return student
        if (classroom_id, student_id) in self.loader:
            student = await self.loader.load((classroom_id, student_id))
            if student is not None:
                return student
        raise self._no_student(classroom_id, student_id)

    @staticmethod
    def _no_student(classroom_id: str, student_id: str) -> NotFoundError:
        check_id("student", student_id)  # a malformed id is a bad request
        return NotFoundError(f"no student {student_id!r} in classroom {classroom_id!r}")

"""The gRPC servicer: convert the request, call the registry, convert the answer back.

No status codes here: whatever the registry or a converter raises is mapped by
:func:`teacher_service.errors.status_for`, applied to every method in
:mod:`teacher_service.server`.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

from teacher_service import convert
from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.registry import Registry

__all__ = ["TeacherServicer"]

_WATCH_POLL_S = 0.5


class TeacherServicer(pb_grpc.TeacherServiceServicer):
    def __init__(self, registry: Registry, stopping: threading.Event) -> None:
        self.registry = registry
        self.stopping = stopping

    # -- classrooms and students -----------------------------------------------------

    def CreateClassroom(self, request: pb.CreateClassroomRequest, context: Any) -> pb.Classroom:
        info = self.registry.create_classroom(convert.classroom_spec_from_proto(request))
        return convert.classroom_to_proto(info)

    def GetClassroom(self, request: pb.GetClassroomRequest, context: Any) -> pb.Classroom:
        return convert.classroom_to_proto(self.registry.get_classroom(request.classroom_id))

    def ListClassrooms(
        self, request: pb.ListClassroomsRequest, context: Any
    ) -> pb.ListClassroomsResponse:
        classrooms = self.registry.list_classrooms()
        return pb.ListClassroomsResponse(
            classrooms=[convert.classroom_to_proto(c) for c in classrooms]
        )

    def DeleteClassroom(
        self, request: pb.DeleteClassroomRequest, context: Any
    ) -> pb.DeleteClassroomResponse:
        self.registry.delete_classroom(request.classroom_id)
        return pb.DeleteClassroomResponse()

    def AddStudent(self, request: pb.AddStudentRequest, context: Any) -> pb.Student:
        if not request.HasField("teacher"):
            raise ValueError("AddStudent needs a teacher (algorithm and seed)")
        prior, prior_from = None, None
        source = request.prior.WhichOneof("source") if request.HasField("prior") else None
        if source == "from_student":
            prior_from = request.prior.from_student
        elif source == "uploaded":
            prior = convert.prior_from_proto(request.prior.uploaded)
        info = self.registry.add_student(
            request.classroom_id,
            request.student_id,
            convert.teacher_spec_from_proto(request.teacher),
            prior=prior,
            prior_from=prior_from,
        )
        return convert.student_to_proto(info)

    def GetStudent(self, request: pb.GetStudentRequest, context: Any) -> pb.Student:
        info = self.registry.get_student(request.classroom_id, request.student_id)
        return convert.student_to_proto(info)

    # -- tasks and episodes ------------------------------------------------------------

    def SampleTask(self, request: pb.SampleTaskRequest, context: Any) -> pb.Task:
        task = self.registry.sample_task(request.classroom_id, request.student_id)
        return convert.task_to_proto(task)

    def ReportEpisode(
        self, request: pb.ReportEpisodeRequest, context: Any
    ) -> pb.ReportEpisodeResponse:
        if not request.HasField("result"):
            raise ValueError("ReportEpisode needs a result (task_id and reward)")
        result = request.result
        ack = self.registry.report_episode(
            request.classroom_id,
            request.student_id,
            result.task_id,
            result.reward,
            task=list(result.task) or None,
            next_task=request.next_task,
        )
        response = pb.ReportEpisodeResponse(
            duplicate=ack.duplicate,
            episodes=ack.episodes,
            curriculum_changed=ack.curriculum_changed,
        )
        if ack.next is not None:
            response.next.CopyFrom(convert.task_to_proto(ack.next))
        return response

    def RunEpisodes(
        self, request_iterator: Iterator[pb.RunEpisodesRequest], context: Any
    ) -> Iterator[pb.RunEpisodesResponse]:
        first = next(request_iterator, None)
        if first is None:
            return
        if first.WhichOneof("kind") != "open":
            raise ValueError("the first message of RunEpisodes must be 'open' (which student)")
        classroom_id, student_id = first.open.classroom_id, first.open.student_id
        self.registry.open_student(classroom_id, student_id)
        if first.open.first_task:
            task = self.registry.sample_task(classroom_id, student_id)
            yield pb.RunEpisodesResponse(task=convert.task_to_proto(task))
        else:
            yield pb.RunEpisodesResponse()
        for request in request_iterator:
            if request.WhichOneof("kind") != "result":
                raise ValueError("RunEpisodes takes one 'open' message, then only results")
            result = request.result
            ack = self.registry.report_episode(
                classroom_id,
                student_id,
                result.task_id,
                result.reward,
                task=list(result.task) or None,
                next_task=True,
            )
            # A duplicate whose answer is no longer outstanding still gets a task to run.
            nxt = ack.next or self.registry.sample_task(classroom_id, student_id)
            yield pb.RunEpisodesResponse(
                task=convert.task_to_proto(nxt),
                duplicate=ack.duplicate,
                episodes=ack.episodes,
                curriculum_changed=ack.curriculum_changed,
            )

    # -- curriculum --------------------------------------------------------------------

    def GetCurriculumState(
        self, request: pb.GetCurriculumStateRequest, context: Any
    ) -> pb.CurriculumState:
        view = self.registry.curriculum(
            request.classroom_id, request.student_id, request.recent_limit
        )
        return convert.curriculum_to_proto(view)

    def ExportPrior(self, request: pb.ExportPriorRequest, context: Any) -> pb.Prior:
        prior = self.registry.export_prior(request.classroom_id, request.student_id)
        return convert.prior_to_proto(prior)

    def WatchCurriculum(
        self, request: pb.WatchCurriculumRequest, context: Any
    ) -> Iterator[pb.CurriculumState]:
        cid, sid, recent = request.classroom_id, request.student_id, request.recent_limit
        view = self.registry.curriculum(cid, sid, recent)
        yield convert.curriculum_to_proto(view)
        version = view.version
        while context.is_active() and not self.stopping.is_set():
            changed = self.registry.wait_for_change(cid, sid, version, _WATCH_POLL_S, recent)
            if changed is not None:
                version = changed.version
                yield convert.curriculum_to_proto(changed)

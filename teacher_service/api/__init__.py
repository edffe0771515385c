"""Generated gRPC code for ``proto/classroom/v1/teacher.proto`` (do not edit by hand).

Regenerate with ``proto/generate.sh``; ``tests/teacher_service/test_service_proto.py``
fails when the committed files differ from a fresh generation.
"""

from teacher_service.api import teacher_pb2, teacher_pb2_grpc

__all__ = ["MAX_RESULTS_PER_MESSAGE", "SERVICE_NAME", "teacher_pb2", "teacher_pb2_grpc"]

SERVICE_NAME = teacher_pb2.DESCRIPTOR.services_by_name["TeacherService"].full_name

MAX_RESULTS_PER_MESSAGE = 1024
"""Results one EpisodeResults message may hold (the proto's "1 to 1,024 results")."""

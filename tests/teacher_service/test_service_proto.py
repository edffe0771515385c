"""The committed generated code is exactly what proto/generate.sh produces (CI drift check)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GENERATED = ("teacher_pb2.py", "teacher_pb2.pyi", "teacher_pb2_grpc.py", "teacher_pb2_grpc.pyi")


def test_generated_code_matches_the_proto(tmp_path: Path) -> None:
    result = subprocess.run(
        ["bash", str(ROOT / "proto" / "generate.sh"), str(tmp_path)],
        capture_output=True,
        text=True,
        env={"PYTHON": sys.executable, "PATH": "/usr/bin:/bin"},
        timeout=120,
        check=False,
    )
    if result.returncode != 0:
        pytest.fail(f"proto/generate.sh failed:\n{result.stderr}")
    for name in GENERATED:
        fresh = (tmp_path / name).read_bytes()
        committed = (ROOT / "teacher_service" / "api" / name).read_bytes()
        assert fresh == committed, (
            f"teacher_service/api/{name} differs from a fresh generation of "
            "proto/classroom/v1/teacher.proto: run proto/generate.sh and commit the result"
        )


def test_service_descriptor_names_the_contract() -> None:
    from teacher_service.api import SERVICE_NAME, teacher_pb2

    assert SERVICE_NAME == "classroom.v1.TeacherService"
    methods = {m.name for m in teacher_pb2.DESCRIPTOR.services_by_name["TeacherService"].methods}
    assert {
        "CreateClassroom",
        "GetClassroom",
        "ListClassrooms",
        "DeleteClassroom",
        "AddStudent",
        "SampleTask",
        "ReportEpisode",
        "RunEpisodes",
        "GetCurriculumState",
        "ExportPrior",
        "WatchCurriculum",
    } <= methods

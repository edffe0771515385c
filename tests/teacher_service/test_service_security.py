"""Bearer tokens and TLS: every call but health needs the token; TLS with a self-signed cert."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.auth import read_token_file
from teacher_service.client import TeacherClient
from teacher_service.errors import UnauthenticatedError
from teacher_service.server import create_server

TOKEN = "s3cret-token"


def test_token_guards_every_call_but_health() -> None:
    server, port = create_server("127.0.0.1:0", token=TOKEN)
    server.start()
    try:
        address = f"127.0.0.1:{port}"
        with TeacherClient(address, token=TOKEN) as good:
            good.create_classroom("room", [0], [1])
            good.add_student("room", "s", "random", seed=1)
            with good.episodes("room", "s") as stream:
                task = stream.first()
                stream.report(task.task_id, 1.0)
        for token in (None, "wrong", TOKEN + "x"):
            with TeacherClient(address, token=token, retries=1) as bad:
                assert bad.health() == "SERVING"  # health stays open for probes
                with pytest.raises(UnauthenticatedError, match="Bearer"):
                    bad.list_classrooms()
                with pytest.raises(UnauthenticatedError):
                    bad.episodes("room", "s").first()
                with pytest.raises(UnauthenticatedError):
                    next(bad.watch_curriculum("room", "s", timeout=5))
        channel = grpc.insecure_channel(address)
        stub = pb_grpc.TeacherServiceStub(channel)
        with pytest.raises(grpc.RpcError) as info:
            stub.GetClassroom(
                pb.GetClassroomRequest(classroom_id="room"),
                timeout=5,
                metadata=(("authorization", f"Basic {TOKEN}"),),
            )
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        channel.close()
    finally:
        server.stop(0.5)


def test_token_file(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text(f"  {TOKEN}\n")
    assert read_token_file(path) == TOKEN
    path.write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        read_token_file(path)


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, bytes]:
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a self-signed certificate")
    folder = tmp_path_factory.mktemp("tls")
    subprocess.run(
        [
            *("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1"),
            *("-keyout", str(folder / "key.pem"), "-out", str(folder / "cert.pem")),
            *("-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return (folder / "cert.pem").read_bytes(), (folder / "key.pem").read_bytes()


def test_tls_with_a_self_signed_certificate(certificate: tuple[bytes, bytes]) -> None:
    cert, key = certificate
    server, port = create_server("127.0.0.1:0", tls_cert=cert, tls_key=key, token=TOKEN)
    server.start()
    try:
        with TeacherClient(f"localhost:{port}", token=TOKEN, tls=cert) as client:
            client.create_classroom("room", [0, 0], [1, 1])
            assert [c.classroom_id for c in client.list_classrooms()] == ["room"]
        # Plaintext against a TLS port fails; so does TLS without trusting the cert.
        with TeacherClient(f"localhost:{port}", token=TOKEN, retries=1, timeout=2) as plain:
            with pytest.raises(Exception, match="UNAVAILABLE"):
                plain.list_classrooms()
        channel = grpc.secure_channel(f"localhost:{port}", grpc.ssl_channel_credentials())
        health = health_pb2_grpc.HealthStub(channel)
        with pytest.raises(grpc.RpcError) as info:
            health.Check(health_pb2.HealthCheckRequest(), timeout=2)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        channel.close()
    finally:
        server.stop(0.5)


def test_loopback_is_the_default_address() -> None:
    import inspect

    from teacher_service.server import create_server as create

    assert inspect.signature(create).parameters["address"].default.startswith("127.0.0.1:")

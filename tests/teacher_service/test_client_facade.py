"""TeacherClient as a facade of AsyncTeacherClient: one API (the same methods, parameters
and docstrings), run on the right event loop from any thread, refusals that say why."""

from __future__ import annotations

import asyncio
import inspect
import pickle
import threading
import time

import pytest

from teacher_service.client import (
    AsyncEpisodeStream,
    AsyncTeacherClient,
    EpisodeStream,
    TeacherClient,
)
from teacher_service.client import sync as sync_module
from teacher_service.errors import UnauthenticatedError
from teacher_service.server import create_server
from teacher_service.testing import running_service


def public_methods(cls: type) -> dict[str, object]:
    return {
        name: member
        for name, member in vars(cls).items()
        if callable(member) and not name.startswith("_") and name != "from_config"
    }


@pytest.mark.parametrize(
    ("blocking", "aio"),
    [(TeacherClient, AsyncTeacherClient), (EpisodeStream, AsyncEpisodeStream)],
)
def test_the_facade_has_the_asyncio_methods_with_the_same_parameters(
    blocking: type, aio: type
) -> None:
    ours, theirs = public_methods(blocking), public_methods(aio)
    assert ours.keys() == theirs.keys()
    for name, method in ours.items():
        # Names, kinds, defaults and annotations; the first one (self) aside.
        mine = list(inspect.signature(method).parameters.values())[1:]
        other = list(inspect.signature(theirs[name]).parameters.values())[1:]
        assert mine == other, name
        if getattr(method, "__wrapped__", None) is not None:
            assert method.__wrapped__ is theirs[name], name
            assert method.__doc__ == theirs[name].__doc__, name
            assert not inspect.iscoroutinefunction(method), name
    assert len(ours) >= 3  # the walk saw the methods


def test_calls_from_the_main_thread_other_threads_and_a_running_loop() -> None:
    """One asyncio client (one channel) per loop: the main thread's private loop and the
    shared loop thread, used both from other threads and from inside an event loop."""
    with running_service() as (_, client):
        client.create_classroom("room", [0], [1])
        client.add_student("room", "s", "random", seed=1)
        assert len(client._clients) == 1
        seen: list[int] = []

        def in_thread() -> None:
            seen.append(client.get_student("room", "s").episodes)
            with client.episodes("room", "s") as stream:
                task = stream.first()
                stream.report(task.task_id, 0.5)

        threads = [threading.Thread(target=in_thread) for _ in range(3)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        assert len(seen) == 3 and len(client._clients) == 2

        async def in_loop() -> int:
            return client.get_student("room", "s").episodes

        assert asyncio.run(in_loop()) == 3
        assert len(client._clients) == 2
        loops = {thread.name for thread in threading.enumerate()}
        assert "teacher-client" in loops
        # A stream made here and used from another thread goes on there.
        stream = client.episodes("room", "s")
        task = stream.first()
        box: dict[str, object] = {}
        worker = threading.Thread(target=lambda: box.update(t=stream.report(task.task_id, 1.0)))
        worker.start()
        worker.join(60)
        assert stream.last is not None and stream.last.episodes == 4
        stream.report(box["t"].task_id, 1.0)
        stream.close()
        assert client.get_student("room", "s").episodes == 5


def test_closing_a_watch_ends_its_call(tmp_path) -> None:
    with running_service() as (server, client):
        client.create_classroom("room", [0], [1])
        client.add_student("room", "s", "random", seed=1)
        watch = client.watch_curriculum("room", "s", timeout=60)
        assert next(watch).state.algorithm == "random"
        assert server._servicer.open_streams == 1
        watch.close()
        deadline = time.monotonic() + 10
        while server._servicer.open_streams and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server._servicer.open_streams == 0


def test_a_refused_stream_says_why_every_time() -> None:
    """A server that refuses the call before the opening goes out: grpc.aio loses that
    status on the failed write (about one time in six here); the stream asks again."""
    server, port = create_server("127.0.0.1:0", token="right")
    server.start()
    try:
        address = f"127.0.0.1:{port}"
        with TeacherClient(address, token="right") as good:
            good.create_classroom("room", [0], [1])
            good.add_student("room", "s", "random", seed=1)
        with TeacherClient(address, token="wrong", retries=1) as bad:
            for _ in range(40):
                with pytest.raises(UnauthenticatedError, match="Bearer"):
                    bad.episodes("room", "s").first()

        async def asynchronous() -> None:
            async with AsyncTeacherClient(address, token="wrong", retries=1) as client:
                for _ in range(40):
                    with pytest.raises(UnauthenticatedError, match="Bearer"):
                        await client.episodes("room", "s").first()

        asyncio.run(asynchronous())
    finally:
        server.stop(0.5)


def test_a_client_in_another_process_opens_its_own_connection(monkeypatch) -> None:
    """After a fork (the pid changed) the parent's channels are left alone and new ones
    opened; a pickled client is its configuration."""
    with running_service() as (_, client):
        client.create_classroom("room", [0], [1])
        parents = client._clients
        real = sync_module.os.getpid()
        monkeypatch.setattr(sync_module.os, "getpid", lambda: real + 1)
        assert [c.classroom_id for c in client.list_classrooms()] == ["room"]
        assert client.pid == real + 1
        assert set(client._clients.values()).isdisjoint(parents.values())
        assert any(parents is left for left in sync_module._left_in_parent)
        monkeypatch.undo()
        copy = pickle.loads(pickle.dumps(client))
        assert copy.config == client.config and copy.timeout == client.timeout
        with copy:
            assert copy.get_classroom("room").classroom_id == "room"
        copy_aio = pickle.loads(pickle.dumps(AsyncTeacherClient.from_config(client.config)))
        assert copy_aio.config == client.config

"""The live dashboard over HTTP on loopback: pages, 404s, read-only, the token, live pushes
driven by the registry's watchers, and nothing per report while no page is open."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teacher_service.client import TeacherClient
from teacher_service.dashboard import parse_http_address
from teacher_service.dashboard.figures import ellipse_path, in_list_figure, packed, unpacked
from teacher_service.dashboard.introspect import InList
from teacher_service.dashboard.pages import markdown_table, pool_choice
from teacher_service.models import ClassroomChoice, Neighbour
from teacher_service.server import create_server
from tests.teacher_service.conftest import handmade_prior
from tests.teacher_service.dashboard_support import (
    HIGH,
    LOW,
    NAMES,
    REWARDS,
    EventStream,
    drive,
    figure,
    get,
    toy,
    wait_until,
)

ROOM = "room"


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[Any, TeacherClient, str]]:
    server, port = create_server("127.0.0.1:0", http="127.0.0.1:0")
    server.start()
    client = TeacherClient(f"127.0.0.1:{port}", timeout=30)
    client.create_classroom(ROOM, LOW, HIGH, NAMES, REWARDS)
    client.add_student(ROOM, "alp", "alp-gmm", seed=1, hyperparameters={"fit_rate": 50})
    client.add_student(ROOM, "in", "in-r", seed=2, prior=handmade_prior([0.1, 0.2, 0.9]))
    drive(client, ROOM, "alp", toy(), 120)
    drive(client, ROOM, "in", toy(4), 30)
    try:
        yield server, client, server.dashboard.url
    finally:
        client.close()
        server.stop()


def _no_trace(body: str) -> None:
    assert "Traceback" not in body and 'File "' not in body


def test_pages_answer_and_bad_paths_are_404(served: Any) -> None:
    _, _, url = served
    status, headers, body = get(url)
    assert status == 200 and 'data-stream="/stream/classrooms"' in body
    assert headers["X-Frame-Options"] == "DENY"
    status, _, body = get(url + "students/room/alp")
    assert status == 200 and "/stream/students/room/alp?x=0&amp;y=1" in body
    status, _, body = get(url + "static/plotly.min.js")
    assert status == 200 and len(body) > 1_000_000  # the package's own copy, no CDN
    for path in (
        "nowhere",
        "students/room/nobody",
        "students/nothere/alp",
        "students/room/alp?x=2",
        "students/room/alp?y=banana",
        "students/bad%20id/x",
        "students/room/" + "x" * 300,
        "stream/students/room/nobody",
        "stream/students/room/alp?x=-1",
        "static/../server.py",
        "static/secret.txt",
        "experiment",
        "stream/experiment",
    ):
        status, _, body = get(url + path)
        assert status == 404, path
        _no_trace(body)


def test_read_only(served: Any) -> None:
    _, client, url = served
    before = client.get_student(ROOM, "alp").episodes
    for path in ("", "students/room/alp", "stream/classrooms", "login?next=/x"):
        for method in ("POST", "PUT", "DELETE", "PATCH"):
            if path.startswith("login") and method == "POST":
                continue
            status, _, body = get(url + path, method=method, data=b"x=1")
            assert status == 405, (method, path)
            _no_trace(body)
    assert client.get_student(ROOM, "alp").episodes == before


def test_student_stream_pushes_each_new_report(served: Any) -> None:
    server, client, url = served
    stream = EventStream(url + "stream/students/room/alp")
    try:
        first = stream.wait_for(stream.updates)[0]
        tasks = figure(first["tasks"])
        points, means = tasks["data"][0], tasks["data"][1]
        assert len(unpacked(points["x"])) == len(unpacked(points["marker"]["color"])) == 120
        shapes = tasks["layout"]["shapes"]
        assert shapes and len(shapes) == len(means["x"])  # an ellipse per Gaussian
        assert all(s["path"].startswith("M ") and s["path"].endswith(" Z") for s in shapes)
        assert unpacked(figure(first["returns"])["data"][0]["x"])[-1] == 120
        history = figure(first["history"])
        assert len(history["layout"]["sliders"][0]["steps"]) == 2  # fits at 50 and 100
        assert 'id="episodes">120<' in first["info"]["html"]

        drive(client, ROOM, "alp", toy(5), 30)
        later = stream.wait_for(
            lambda: [u for u in stream.updates() if 'id="episodes">150<' in u["info"]["html"]]
        )[0]
        assert unpacked(figure(later["returns"])["data"][0]["x"])[-1] == 150
        assert "history" in later  # the refit at 150 changed the curriculum
        assert len(figure(later["history"])["layout"]["sliders"][0]["steps"]) == 3
        # Quiet without reports: nothing but keep-alives.
        time.sleep(1.2)
        count = len(stream.updates())
        time.sleep(1.2)
        assert len(stream.updates()) == count
    finally:
        stream.close()
    # The last page gone: no listener left on the report path, no feed, no watch.
    student = server.registry._students[ROOM]["alp"]
    wait_until(lambda: not server.dashboard.hub.feeds, what="the feed to stop")
    assert student.watchers.listening == []
    assert student.watchers._queues == {}


def test_in_list_and_pairs_of_dimensions(served: Any) -> None:
    _, _, url = served
    stream = EventStream(url + "stream/students/room/in?x=1&y=0")
    try:
        first = stream.wait_for(stream.updates)[0]
        bars = figure(first["inlist"])
        assert bars["data"][0]["x"] == [1, 2, 3]
        assert bars["data"][0]["y"] == [0.1, 0.2, 0.9]
        tasks = figure(first["tasks"])
        assert tasks["layout"]["xaxis"]["title"]["text"] == NAMES[1]
        assert tasks["layout"]["shapes"][0]["line"]["dash"] == "dash"  # an IN niche
    finally:
        stream.close()


def test_classrooms_stream_lists_students_with_activity(served: Any) -> None:
    _, client, url = served
    stream = EventStream(url + "stream/classrooms")
    try:
        html = stream.wait_for(stream.updates)[0]["classrooms"]["html"]
        assert 'href="/students/room/alp"' in html and "alp-gmm (seed 1)" in html
        assert 'data-student="in"' in html
        drive(client, ROOM, "in", toy(6), 5)
        rows = stream.wait_for(
            lambda: [
                u["classrooms"]["html"]
                for u in stream.updates()
                if re.search(
                    r'data-student="in".*?class="episodes">3[5-9]<', u["classrooms"]["html"]
                )
            ]
        )
        assert 'class="badge live">live<' in rows[-1]
    finally:
        stream.close()


def test_deleted_classroom_ends_its_pages(served: Any) -> None:
    _, client, url = served
    client.create_classroom("brief", LOW, HIGH, NAMES, REWARDS)
    client.add_student("brief", "s", "random", seed=0)
    drive(client, "brief", "s", toy(), 3)
    stream = EventStream(url + "stream/students/brief/s")
    try:
        stream.wait_for(stream.updates)
        client.delete_classroom("brief")
        stream.wait_for(lambda: [d for n, d in stream.events if n == "gone"])
        assert stream.ended.wait(5)
    finally:
        stream.close()


def test_token_guards_every_page(tmp_path: Path) -> None:
    token = "s3cret-token"
    server, _ = create_server("127.0.0.1:0", token=token, http="127.0.0.1:0")
    server.start()
    url = server.dashboard.url
    try:
        status, _, body = get(url)
        assert status == 401 and 'action="/login"' in body and "s3cret" not in body
        for path in ("students/a/b", "stream/classrooms", "static/plotly.min.js", "nowhere"):
            assert get(url + path)[0] == 401, path
        assert get(url, {"Authorization": "Bearer wrong"})[0] == 401
        assert get(url, {"Cookie": "classroom_token=wrong"})[0] == 401
        assert get(url, {"Authorization": f"Bearer {token}"})[0] == 200
        status, _, _ = get(url + "login", method="POST", data=b"token=nope&next=/")
        assert status == 401
        status, headers, _ = get(
            url + "login", method="POST", data=f"token={token}&next=//evil.example/".encode()
        )
        assert status == 303 and headers["Location"] == "/"  # no open redirect
        cookie = headers["Set-Cookie"]
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
        value = cookie.split(";")[0]
        status, _, body = get(url, {"Cookie": value})
        assert status == 200 and "Classrooms" in body
    finally:
        server.stop()


def test_stop_ends_open_streams() -> None:
    server, _ = create_server("127.0.0.1:0", http="127.0.0.1:0")
    server.start()
    stream = EventStream(server.dashboard.url + "stream/classrooms")
    stream.wait_for(stream.updates)
    started = time.monotonic()
    server.stop()
    assert stream.ended.wait(10)
    assert time.monotonic() - started < 10
    assert [d for n, d in stream.events if n == "gone"]


def test_addresses_default_to_loopback_and_bad_ones_refuse() -> None:
    assert parse_http_address("8080") == ("127.0.0.1", 8080)
    assert parse_http_address(":8080") == ("127.0.0.1", 8080)
    assert parse_http_address("[::1]:0") == ("::1", 0)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_http_address("localhost:http")
    with pytest.raises(ValueError, match="cannot listen"):
        create_server("127.0.0.1:0", http="192.0.2.1:0")  # not this machine's address


def test_serve_prints_the_dashboard_url(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "orchestration.cli", "serve", "--address", "127.0.0.1:0"]
    process = subprocess.Popen(
        [*command, "--db", str(tmp_path / "t.db"), "--http", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert process.stdout is not None
        assert process.stdout.readline().startswith("serving on 127.0.0.1:")
        line = process.stdout.readline()
        match = re.fullmatch(r"dashboard on (http://127\.0\.0\.1:\d+/)\n", line)
        assert match, line
        assert get(match.group(1))[0] == 200
    finally:
        process.terminate()
        process.communicate(timeout=30)
    assert process.returncode == 0


# -- the pieces -------------------------------------------------------------------------


def test_ellipse_path_lies_on_the_two_sigma_ellipse() -> None:
    mean, cov = np.array([1.0, 3.0]), np.array([[0.5, 0.2], [0.2, 0.3]])
    numbers = [float(v) for v in re.findall(r"-?[\d.]+(?:e-?\d+)?", ellipse_path(mean, cov))]
    points = np.array(numbers).reshape(-1, 2)
    ends = points[[0, 3, 6, 9, 12]]  # the start and each quarter's end point
    inverse = np.linalg.inv(cov)
    radii = [float((p - mean) @ inverse @ (p - mean)) for p in ends]
    np.testing.assert_allclose(radii, 4.0, rtol=1e-3)


def test_in_list_figure_marks_the_position() -> None:
    bars = in_list_figure(InList(((), (), ()), (0.1, 0.5, 0.7), index=1, variant="r"))
    colours = bars["data"][0]["marker"]["color"]
    assert colours[1] != colours[0] == colours[2]
    assert "position 2 of 3" in bars["layout"]["title"]["text"]


def test_pool_choice_and_table_fragments_escape() -> None:
    choice = ClassroomChoice(
        elders=("e1", "<e2>"),
        excluded={"<e3>": "other <kind>"},
        k=2,
        pretrain_episodes=10,
        pretest_due=False,
        elder="<e2>",
        pretest_episode=10,
        neighbours=(Neighbour("<e2>", 0.1, 1.5), Neighbour("e1", 0.4, 1.0)),
    )
    html = pool_choice(choice)
    assert "<e2>" not in html and "&lt;e2&gt;" in html and 'class="chosen"' in html
    table = markdown_table("| a | <b> |\n|---|---|\n| 1 | 2 |\n\nnote <x>")
    assert "<th>&lt;b&gt;</th>" in table and "<td>2</td>" in table and "note &lt;x&gt;" in table


def test_return_curve_starts_from_the_teachers_record() -> None:
    from types import SimpleNamespace

    from teacher_service.dashboard.introspect import recorded_returns
    from teacher_service.dashboard.live import MAX_CURVE, ReturnCurve
    from teacher_service.teachers import make_teacher

    teacher = make_teacher("alp-gmm", LOW, HIGH, seed=1, reward_range=(-100.0, 300.0))
    for i in range(30):
        teacher.update(teacher.sample_task(), -100.0 + 10 * i)
    np.testing.assert_allclose(recorded_returns(teacher), np.arange(30) / 40)
    assert recorded_returns(make_teacher("random", LOW, HIGH, seed=1)) is None

    curve = ReturnCurve()
    curve.seed(10_000, np.linspace(0.0, 1.0, 10_000))  # episodes 1 to 10,000
    assert len(curve.returns) == MAX_CURVE // 2 and curve.last == 10_000
    assert curve.episodes[-1] == 9995.5  # the mean of the last block of 10
    view = SimpleNamespace(state=SimpleNamespace(episodes=10_500), recent_rewards=np.ones(500))
    curve.add(view)
    assert curve.last == 10_500 and curve.episodes[-1] == 10_500 and curve.returns[-1] == 1.0


def test_tls_serves_the_dashboard_over_https(tmp_path: Path) -> None:
    import shutil
    import ssl
    import urllib.request

    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a self-signed certificate")
    cert, key = tmp_path / "c.pem", tmp_path / "k.pem"
    subprocess.run(
        [
            *("openssl", "req", "-x509", "-newkey", "rsa:2048", "-days", "1", "-nodes"),
            *("-keyout", str(key), "-out", str(cert), "-subj", "/CN=localhost"),
            *("-addext", "subjectAltName=IP:127.0.0.1"),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    server, _ = create_server(
        "127.0.0.1:0", tls_cert=cert.read_bytes(), tls_key=key.read_bytes(), http="0"
    )
    server.start()
    try:
        url = server.dashboard.url
        assert url.startswith("https://127.0.0.1:")
        context = ssl.create_default_context(cafile=str(cert))
        with urllib.request.urlopen(url, context=context, timeout=10) as response:
            assert response.status == 200
    finally:
        server.stop()


def test_packed_arrays_round_trip() -> None:
    values = np.array([0.5, -150.25, 350.0, 1e-3])
    spec = packed(values)
    assert spec["dtype"] == "f4" and isinstance(spec["bdata"], str)
    np.testing.assert_allclose(unpacked(spec), values, rtol=1e-6)

"""The dashboard's HTTP server: aiohttp on the teacher service's own event loop.

Read-only: every route is a GET (aiohttp answers HEAD too, and 405 to anything else),
except ``POST /login``, which only sets the token cookie. With a token (the service's
``--token-file``) every route but ``/login`` needs it, as ``Authorization: Bearer
<token>`` or the ``classroom_token`` cookie that the login form sets; without it a page
answers 401 with the form, anything else a plain 401. An unknown path, classroom,
student or dimension answers 404; an error answers 500 with one line and no traceback
(it is logged). The live parts are Server-Sent Events streams (``/stream/...``): an
``update`` event per change, a comment every :data:`KEEPALIVE_S`, and a ``gone`` event
when the student goes away or the service stops.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import web

from teacher_service.dashboard import pages
from teacher_service.dashboard.live import Hub, Subscriber, message, parse_pair
from teacher_service.errors import DataLossError, NotFoundError

__all__ = ["COOKIE", "KEEPALIVE_S", "MAX_STREAMS", "build_app", "plotly_js_path"]

log = logging.getLogger("teacher_service.dashboard")

COOKIE = "classroom_token"
KEEPALIVE_S = 15.0
MAX_STREAMS = 64
"""Event streams open at once; one more is answered 503."""
_STATIC = Path(__file__).with_name("static")
_OPEN = ("/login", "/favicon.ico")
"""The only paths a request without the token gets: the login form, and no icon."""
_STATIC_FILES = {
    "dashboard.js": "text/javascript",
    "dashboard.css": "text/css",
}
_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    # Plotly sets inline styles, and its WebGL traces compile shaders with Function().
    "Content-Security-Policy": (
        "default-src 'self'; script-src 'self' 'unsafe-eval'; style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data: blob:; frame-ancestors 'none'; form-action 'self'"
    ),
}


def plotly_js_path() -> Path:
    """plotly.min.js as the ``plotly`` Python package ships it (no CDN, works offline)."""
    path = Path(str(resources.files("plotly") / "package_data" / "plotly.min.js"))
    if not path.is_file():
        raise RuntimeError(f"the plotly package has no {path}; reinstall plotly")
    return path


def _html(text: str, status: int = 200) -> web.Response:
    return web.Response(text=text, status=status, content_type="text/html", headers=_HEADERS)


def _safe_next(path: str) -> str:
    """Only a path of this site: no open redirect through the login form."""
    if not path.startswith("/") or path.startswith("//") or "\\" in path:
        return "/"
    return path


def build_app(hub: Hub, token: str | None, secure_cookie: bool = False) -> web.Application:
    streams: set[asyncio.Task[Any]] = set()
    plotly_js = plotly_js_path()

    def authorised(request: web.Request) -> bool:
        if token is None:
            return True
        header = request.headers.get("Authorization", "")
        given = header[7:] if header.startswith("Bearer ") else request.cookies.get(COOKIE, "")
        return hmac.compare_digest(given.encode(), token.encode())

    @web.middleware
    async def guard(
        request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        if request.path not in _OPEN and not authorised(request):
            if request.method == "GET" and not request.path.startswith(("/stream/", "/static/")):
                return _html(pages.login_page(request.path_qs, failed=False), 401)
            return web.Response(text="401: a token is needed", status=401, headers=_HEADERS)
        try:
            return await handler(request)
        except web.HTTPNotFound:
            return _html(pages.message_page("Not found", "There is no such page."), 404)
        except web.HTTPException:
            raise
        except (NotFoundError, ValueError, KeyError) as error:
            # A malformed id is a ValueError: a bad path either way.
            text = str(error) if isinstance(error, NotFoundError) else "no such page"
            return _html(pages.message_page("Not found", text), 404)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("dashboard: %s %s failed", request.method, request.path)
            return web.Response(text="500: internal error (logged)", status=500, headers=_HEADERS)

    async def login_form(request: web.Request) -> web.Response:
        return _html(pages.login_page(_safe_next(request.query.get("next", "/")), failed=False))

    async def login(request: web.Request) -> web.Response:
        form = await request.post()
        given, next_path = str(form.get("token", "")), _safe_next(str(form.get("next", "/")))
        if token is not None and not hmac.compare_digest(given.encode(), token.encode()):
            return _html(pages.login_page(next_path, failed=True), 401)
        response = web.HTTPSeeOther(next_path, headers=_HEADERS)
        if token is not None:
            response.set_cookie(
                COOKIE, token, httponly=True, samesite="Strict", secure=secure_cookie, path="/"
            )
        raise response

    async def static(request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        if name == "plotly.min.js":
            return web.FileResponse(plotly_js, headers={"Content-Type": "text/javascript"})
        if name not in _STATIC_FILES:
            raise web.HTTPNotFound()
        return web.FileResponse(_STATIC / name, headers={"Content-Type": _STATIC_FILES[name]})

    async def favicon(request: web.Request) -> web.Response:
        return web.Response(status=204, headers=_HEADERS)

    async def classrooms(request: web.Request) -> web.Response:
        return _html(pages.classrooms_page(hub.experiment is not None))

    async def student_page(request: web.Request) -> web.Response:
        cid, sid = request.match_info["classroom"], request.match_info["student"]
        info = await hub.registry.get_student(cid, sid)  # NotFoundError, ValueError: 404
        spec = (await hub.registry.get_classroom(cid)).spec
        pair = parse_pair(spec.dim, request.query.get("x"), request.query.get("y"))
        if info.unavailable:
            text = f"The service cannot serve {sid}: {info.unavailable}"
            return _html(pages.message_page("Unavailable", text))
        return _html(pages.student_page(cid, sid, spec.names, pair, hub.experiment is not None))

    async def experiment_page(request: web.Request) -> web.Response:
        if hub.experiment is None:
            raise NotFoundError(
                "this service runs no experiment (the dashboard of `classroom run`)"
            )
        return _html(pages.experiment_page())

    async def stream(
        request: web.Request,
        join: Callable[[], Awaitable[Subscriber]],
        leave: Callable[[Subscriber], None],
    ) -> web.StreamResponse:
        if len(streams) >= MAX_STREAMS:
            return web.Response(text="503: too many open pages", status=503, headers=_HEADERS)
        subscriber = await join()
        task = asyncio.current_task()
        assert task is not None
        streams.add(task)
        response = web.StreamResponse(
            headers={**_HEADERS, "Content-Type": "text/event-stream", "X-Accel-Buffering": "no"}
        )
        try:
            await response.prepare(request)
            await response.write(b"retry: 2000\n\n")
            while True:
                parts = await subscriber.next(KEEPALIVE_S)
                if parts:
                    await response.write(f"event: update\ndata: {message(parts)}\n\n".encode())
                if subscriber.gone is not None:
                    data = json.dumps({"reason": subscriber.gone})
                    await response.write(f"event: gone\ndata: {data}\n\n".encode())
                    break
                if not parts:
                    await response.write(b": keepalive\n\n")
        except (ConnectionResetError, ConnectionError):
            pass  # the page went away
        finally:
            streams.discard(task)
            leave(subscriber)
        return response

    async def student_stream(request: web.Request) -> web.StreamResponse:
        cid, sid = request.match_info["classroom"], request.match_info["student"]
        spec = (await hub.registry.get_classroom(cid)).spec
        pair = parse_pair(spec.dim, request.query.get("x"), request.query.get("y"))
        try:
            return await stream(
                request,
                lambda: hub.join_student(cid, sid, pair),
                lambda s: hub.leave_student((cid, sid), s),
            )
        except DataLossError as error:
            raise NotFoundError(f"student {sid!r} is unavailable: {error}") from None

    async def classrooms_stream(request: web.Request) -> web.StreamResponse:
        return await stream(request, hub.join_classrooms, hub.leave_classrooms)

    async def experiment_stream(request: web.Request) -> web.StreamResponse:
        if hub.experiment is None:
            raise NotFoundError("this service runs no experiment")
        return await stream(request, hub.join_experiment, hub.leave_experiment)

    app = web.Application(middlewares=[guard], client_max_size=64 * 1024)
    app.router.add_get("/", classrooms)
    app.router.add_get("/login", login_form)
    app.router.add_get("/favicon.ico", favicon)
    app.router.add_post("/login", login)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/students/{classroom}/{student}", student_page)
    app.router.add_get("/experiment", experiment_page)
    app.router.add_get("/stream/classrooms", classrooms_stream)
    app.router.add_get("/stream/students/{classroom}/{student}", student_stream)
    app.router.add_get("/stream/experiment", experiment_stream)

    async def end_streams(app: web.Application) -> None:
        hub.close()
        for task in list(streams):
            task.cancel()

    app.on_shutdown.append(end_streams)
    return app

"""The live dashboard of the teacher service (``classroom serve --http HOST:PORT``).

A read-only web view served from the service's own process and event loop, fed by the
registry's watchers (:mod:`.live`): the classrooms, each student's task space, mixture,
IN list, pool choice, returns and refit history, and (embedded in ``classroom run``) the
experiment. Charts are Plotly's, whose JavaScript ships inside the ``plotly`` Python
package; the HTTP server is aiohttp (:mod:`.web`). :mod:`.tensorboard` writes the
curricula to TensorBoard (``--tensorboard DIR``).

>>> dashboard = loop.call(start_dashboard(registry, "127.0.0.1:0", token=None))
>>> dashboard.url
'http://127.0.0.1:40123/'
"""

from __future__ import annotations

import socket
import ssl
import tempfile
from pathlib import Path
from typing import Any

from teacher_service.dashboard.live import ExperimentSource, Hub

__all__ = ["Dashboard", "ExperimentSource", "parse_http_address", "start_dashboard"]


def parse_http_address(address: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[V6]:PORT`` or a bare ``PORT`` (loopback); ValueError if neither."""
    host, sep, port = address.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", address
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--http wants HOST:PORT or PORT, not {address!r}") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"--http port {number} is out of range")
    return host, number


class Dashboard:
    """A running dashboard; :attr:`url` is where it answers."""

    def __init__(self, hub: Hub, runner: Any, url: str) -> None:
        self.hub = hub
        self._runner = runner
        self.url = url

    def set_experiment(self, source: ExperimentSource | None) -> None:
        """Show ``source`` on the experiment page (any thread: one attribute store)."""
        self.hub.experiment = source

    async def close(self) -> None:
        """End every open page's stream and stop listening (on the loop)."""
        await self._runner.cleanup()


def _ssl_context(cert: bytes, key: bytes) -> ssl.SSLContext:
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    with tempfile.TemporaryDirectory(prefix="classroom-tls-") as folder:
        cert_file, key_file = Path(folder) / "cert.pem", Path(folder) / "key.pem"
        cert_file.write_bytes(cert)
        key_file.write_bytes(key)
        context.load_cert_chain(cert_file, key_file)
    return context


async def start_dashboard(
    registry: Any,
    address: str,
    token: str | None = None,
    tls: tuple[bytes, bytes] | None = None,
) -> Dashboard:
    """Serve the dashboard of ``registry`` on ``address`` (on the registry's loop).

    ``token``: every page needs it (the service's ``--token-file``); ``tls``: the PEM
    certificate and key of the gRPC server, to serve HTTPS with them. Raises ValueError
    when the address cannot be bound."""
    from aiohttp import web

    from teacher_service.dashboard.web import build_app

    host, port = parse_http_address(address)
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.create_server((host, port), family=family, backlog=128)
    except OSError as error:
        raise ValueError(f"the dashboard cannot listen on {address!r}: {error.strerror}") from None
    hub = Hub(registry)
    app = build_app(hub, token, secure_cookie=tls is not None)
    runner = web.AppRunner(app, handler_cancellation=True, access_log=None, shutdown_timeout=2.0)
    await runner.setup()
    site = web.SockSite(runner, sock, ssl_context=None if tls is None else _ssl_context(*tls))
    await site.start()
    hub.start()
    bound = sock.getsockname()[1]
    shown = f"[{host}]" if ":" in host else host
    scheme = "https" if tls is not None else "http"
    return Dashboard(hub, runner, f"{scheme}://{shown}:{bound}/")

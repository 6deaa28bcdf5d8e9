"""Who may talk to the studio: a same-origin check and an optional secret token.

viser accepts a WebSocket from any page the user's browser opens, so any web site could drive a
studio on ``127.0.0.1``. :class:`AccessGuard` runs before viser sees a request and answers
``403`` when

* the ``Host`` header is not the studio's own (a loopback name or the configured host, with the
  studio's port; any name when bound to a wildcard address, where the token is required) -- this
  stops DNS rebinding;
* a browser's ``Origin`` header (always sent on WebSocket handshakes) differs from
  ``http(s)://<Host>`` -- this stops cross-site WebSockets;
* a token is required and neither ``?token=`` nor the ``grim_studio_token_<port>`` cookie carries
  it. Opening the printed ``/?token=...`` URL sets that cookie, so the viewer's own WebSocket
  (which drops the page's query string) carries the token.

Hook point: viser builds its ``process_request`` inside ``WebsockServer._background_worker`` and
passes it to ``websockets.asyncio.server.serve``; :func:`start_viser` replaces that function for
the duration of ``ViserServer(...)`` (under a lock) to wrap the handler, and fails loudly when
viser is a version this hook was not checked against or never called ``serve``.
"""

from __future__ import annotations

import hmac
import http
import http.cookies
import ipaddress
import threading
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qs, urlsplit

import viser
import websockets.asyncio.server as ws_server

#: viser versions whose ``infra/_infra.py`` was read to check the hook (see module docstring).
CHECKED_VISER_VERSIONS = ("1.1.",)

_LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")
_WILDCARD_HOSTS = ("", "0.0.0.0", "::")
_PATCH_LOCK = threading.Lock()


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (the studio is then local-only)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _host_name(host: str) -> str:
    """The name as it appears in a ``Host`` header (IPv6 addresses in brackets)."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host.lower()


class AccessGuard:
    """The checks of one studio server; ``port`` is set once the server is bound."""

    def __init__(self, host: str, token: str | None) -> None:
        self.host = host
        self.token = token
        self.port: int | None = None

    @property
    def cookie_name(self) -> str:
        return f"grim_studio_token_{self.port}"

    def refusal(self, headers: Any, path: str) -> str | None:
        """Why a request with these headers and path is refused, or ``None`` to let it in."""
        if self.port is None:
            return "the studio is starting"
        hosts, origins = headers.get_all("Host"), headers.get_all("Origin")
        if len(hosts) != 1 or len(origins) > 1:
            return "bad Host or Origin header"
        host_header = hosts[0].strip().lower()
        if self.host not in _WILDCARD_HOSTS:
            allowed = {f"{n}:{self.port}" for n in (*_LOOPBACK_NAMES, _host_name(self.host))}
            if host_header not in allowed:
                return "unknown Host"
        elif not host_header.endswith(f":{self.port}"):
            return "unknown Host"
        if origins and origins[0].strip().lower() not in (
            f"http://{host_header}",
            f"https://{host_header}",
        ):
            return "cross-origin request"
        if self.token is not None and not self._has_token(headers, path):
            return "missing or wrong token (open the URL printed by grim-studio serve)"
        return None

    def _has_token(self, headers: Any, path: str) -> bool:
        assert self.token is not None
        given = parse_qs(urlsplit(path).query).get("token", [])
        cookie = http.cookies.SimpleCookie()
        try:
            cookie.load(headers.get("Cookie") or "")
        except http.cookies.CookieError:
            pass
        if self.cookie_name in cookie:
            given.append(cookie[self.cookie_name].value)
        return any(hmac.compare_digest(g.encode(), self.token.encode()) for g in given)

    def wrap(self, process_request: Callable[..., Any] | None) -> Callable[..., Any]:
        """``process_request`` for ``websockets.serve``: refuse, else defer to viser's."""

        def guarded(connection: Any, request: Any) -> Any:
            why = self.refusal(request.headers, request.path)
            if why is not None:
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"Forbidden: {why}\n")
            response = None if process_request is None else process_request(connection, request)
            if response is not None and self.token is not None and response.status_code == 200:
                response.headers["Set-Cookie"] = (
                    f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"
                )
            return response

        return guarded


def start_viser(guard: AccessGuard, *, host: str, port: int, **kwargs: Any) -> viser.ViserServer:
    """``viser.ViserServer(host=host, port=port, **kwargs)`` with ``guard`` in front of it.

    Raises:
        RuntimeError: viser is not a checked version, or it did not start through
            ``websockets.asyncio.server.serve`` (the hook would silently do nothing).
    """
    if not viser.__version__.startswith(CHECKED_VISER_VERSIONS):
        raise RuntimeError(
            f"viser {viser.__version__} is not one the studio's access guard was checked against "
            f"({', '.join(v + '*' for v in CHECKED_VISER_VERSIONS)}); read viser/infra/_infra.py "
            "and update grim_studio/_guard.py"
        )
    real_serve = ws_server.serve
    wrapped = threading.Event()

    def serve(*args: Any, process_request: Any = None, **kw: Any) -> Any:
        wrapped.set()
        return real_serve(*args, process_request=guard.wrap(process_request), **kw)

    with _PATCH_LOCK:
        ws_server.serve = serve  # type: ignore[misc,assignment]
        try:
            server = viser.ViserServer(host=host, port=port, **kwargs)
        finally:
            ws_server.serve = real_serve  # type: ignore[misc]
    if not wrapped.is_set():
        server.stop()
        raise RuntimeError(
            f"viser {viser.__version__} no longer starts through websockets.asyncio.server.serve; "
            "the studio's access guard cannot be installed (update grim_studio/_guard.py)"
        )
    guard.port = server.get_port()
    return server

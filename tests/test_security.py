"""Issue 12: who may drive a running studio, and what its inputs may make it read or allocate."""

from __future__ import annotations

import dataclasses
import socket
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import viser
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from grim.errors import InputError, LoadError
from grim_studio.app import StudioApp, StudioConfig, create_app
from grim_studio.panels.services import OUTSIDE_ROOTS, ServerPaths

PROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture
def studio(tmp_path: Path) -> Iterator[StudioApp]:
    app = create_app(tmp_path / "mem", port=0)
    yield app
    app.stop()


@pytest.fixture
def token_studio(tmp_path: Path) -> Iterator[StudioApp]:
    app = create_app(tmp_path / "mem", port=0, token="s3cret-token")
    yield app
    app.stop()


def _ws_status(
    app: StudioApp, *, origin: str | None, path: str = "/", host: str = "127.0.0.1", **headers: str
) -> int:
    """Open a real WebSocket to ``app`` (``host`` names it in the URL and the ``Host`` header);
    101 when the handshake succeeds, else the HTTP status the studio answered."""
    extra = dict(headers)
    if origin is not None:
        extra["Origin"] = origin
    sock = socket.create_connection(("127.0.0.1", app.port), timeout=10)
    try:
        with connect(
            f"ws://{host}:{app.port}{path}",
            sock=sock,
            subprotocols=[PROTOCOL],  # type: ignore[list-item]
            additional_headers=extra,
            open_timeout=10,
        ):
            return 101
    except InvalidStatus as exc:
        return exc.response.status_code


def test_a_websocket_from_another_site_is_refused(studio: StudioApp) -> None:
    assert _ws_status(studio, origin="http://evil.example") == 403
    assert _ws_status(studio, origin=f"http://evil.example:{studio.port}") == 403


def test_a_websocket_from_the_studios_own_page_is_accepted(studio: StudioApp) -> None:
    assert _ws_status(studio, origin=f"http://127.0.0.1:{studio.port}") == 101
    assert _ws_status(studio, origin=None) == 101  # not a browser: no Origin to check


def test_a_rebound_host_name_is_refused(studio: StudioApp) -> None:
    # DNS rebinding: evil.example resolves to 127.0.0.1, so Origin and Host agree but are foreign.
    evil = f"evil.example:{studio.port}"
    assert _ws_status(studio, origin=f"http://{evil}", host="evil.example") == 403
    with socket.create_connection(("127.0.0.1", studio.port), timeout=10) as sock:
        sock.sendall(f"GET / HTTP/1.1\r\nHost: {evil}\r\n\r\n".encode())
        assert sock.recv(64).startswith(b"HTTP/1.1 403")
    assert _ws_status(studio, origin=f"http://localhost:{studio.port}", host="localhost") == 101


def test_a_loopback_studio_needs_no_token(studio: StudioApp) -> None:
    assert studio.token is None and "token" not in studio.url
    with urllib.request.urlopen(studio.url, timeout=10) as resp:
        assert resp.status == 200


def test_the_token_is_required_when_set(token_studio: StudioApp) -> None:
    own = f"http://127.0.0.1:{token_studio.port}"
    assert _ws_status(token_studio, origin=own) == 403
    assert _ws_status(token_studio, origin=own, path="/?token=wrong") == 403
    assert _ws_status(token_studio, origin=own, path="/?token=s3cret-token") == 101
    cookie = f"grim_studio_token_{token_studio.port}=s3cret-token"
    assert _ws_status(token_studio, origin=own, Cookie=cookie) == 101
    wrong_cookie = f"grim_studio_token_{token_studio.port}=nope"
    assert _ws_status(token_studio, origin=own, Cookie=wrong_cookie) == 403


def test_the_page_needs_the_token_and_hands_the_websocket_a_cookie(
    token_studio: StudioApp,
) -> None:
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(f"http://127.0.0.1:{token_studio.port}/", timeout=10)
    assert err.value.code == 403
    assert token_studio.url.endswith("/?token=s3cret-token")
    with urllib.request.urlopen(token_studio.url, timeout=10) as resp:
        assert resp.status == 200
        cookie = resp.headers["Set-Cookie"]
    assert f"grim_studio_token_{token_studio.port}=s3cret-token" in cookie
    assert "HttpOnly" in cookie


def test_binding_beyond_loopback_generates_a_token(tmp_path: Path) -> None:
    app = create_app(tmp_path / "mem", host="0.0.0.0", port=0)
    try:
        assert app.token is not None and len(app.token) >= 24
        assert app.url.endswith(f"?token={app.token}")
        own = f"http://127.0.0.1:{app.port}"
        assert _ws_status(app, origin=own) == 403
        assert _ws_status(app, origin=own, path=f"/?token={app.token}") == 101
        assert _ws_status(app, origin="http://evil.example", path=f"/?token={app.token}") == 403
    finally:
        app.stop()


# ---- item 2: paths typed in the browser -------------------------------------------------------


def _scene_panel_stub(config: StudioConfig, **fields: str) -> Any:
    """Just what ScenePanel's loaders read before touching the GUI: the allowed paths and
    the RGB-D fields."""
    stub = SimpleNamespace(server_paths=ServerPaths(config.path_roots()))
    for name, value in fields.items():
        setattr(stub, name, SimpleNamespace(value=value))
    stub.depth_scale = SimpleNamespace(value=1000.0)
    return stub


@pytest.fixture
def confined(tmp_path: Path) -> StudioConfig:
    examples = tmp_path / "examples"
    examples.mkdir()
    np.save(examples / "ok.npy", np.random.default_rng(0).normal(size=(50, 3)))
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.json").write_text('{"aws_key": "AKIA-TOP-SECRET", "fx": "hunter2"}')
    np.save(outside / "cloud.npy", np.zeros((50, 3)))
    (examples / "link.npy").symlink_to(outside / "cloud.npy")
    return StudioConfig(memory_dir=tmp_path / "mem", examples_dir=examples)


def test_a_path_outside_the_allowed_folders_gets_one_answer(
    confined: StudioConfig, tmp_path: Path
) -> None:
    paths = ServerPaths(confined.path_roots())
    answers = set()
    for text in (
        "/etc/passwd",  # exists
        "/etc/no-such-file",  # does not
        str(tmp_path / "outside" / "cloud.npy"),
        str(confined.examples_dir / ".." / "outside" / "cloud.npy"),  # climbs out
        str(confined.examples_dir / "link.npy"),  # a symlink inside pointing outside
    ):
        with pytest.raises(InputError) as err:
            paths.check(text)
        answers.add(str(err.value))
    assert answers == {f"path: {OUTSIDE_ROOTS}"}
    assert paths.check(confined.examples_dir / "ok.npy") == (confined.examples_dir / "ok.npy")


def test_the_scene_panel_loads_only_inside_the_allowed_folders(
    confined: StudioConfig, tmp_path: Path
) -> None:
    from grim_studio.panels.scene import ScenePanel

    with pytest.raises(InputError, match="not inside an allowed folder"):
        ScenePanel.load_path(_scene_panel_stub(confined), Path("/etc/passwd"))
    secret = str(tmp_path / "outside" / "secret.json")
    rgbd = _scene_panel_stub(
        confined,
        rgb_path=str(confined.examples_dir / "ok.npy"),
        depth_path=str(confined.examples_dir / "ok.npy"),
        intrinsics=secret,
    )
    with pytest.raises(InputError, match="intrinsics: not inside an allowed folder"):
        ScenePanel._on_load_rgbd(rgbd, None)
    rgbd.rgb_path.value = "/etc/hostname"
    with pytest.raises(InputError, match="colour image: not inside an allowed folder"):
        ScenePanel._on_load_rgbd(rgbd, None)


def test_allow_path_and_the_scene_widen_the_roots(confined: StudioConfig, tmp_path: Path) -> None:
    outside = tmp_path / "outside" / "cloud.npy"
    wider = dataclasses.replace(confined, allowed_paths=(tmp_path / "outside",))
    assert ServerPaths(wider.path_roots()).check(outside) == outside
    with_scene = dataclasses.replace(confined, scene=outside)
    assert ServerPaths(with_scene.path_roots()).check(outside) == outside
    assert ServerPaths(confined.path_roots()).check(confined.memory_dir / "x") is not None


def test_a_json_passed_as_intrinsics_is_never_echoed(tmp_path: Path) -> None:
    from grim.io import load_intrinsics

    for doc in (
        '{"aws_key": "AKIA-TOP-SECRET"}',  # no fx/fy/cx/cy: the keys present stay unsaid
        '{"fx": "AKIA-TOP-SECRET", "fy": 1, "cx": 1, "cy": 1}',  # not a number: unsaid too
        '{"K": "AKIA-TOP-SECRET"}',
        '["AKIA-TOP-SECRET"]',
    ):
        path = tmp_path / "k.json"
        path.write_text(doc)
        with pytest.raises(LoadError) as err:
            load_intrinsics(path)
        assert "AKIA" not in str(err.value) and "aws_key" not in str(err.value), err.value

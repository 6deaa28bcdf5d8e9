"""The one decorator every studio callback goes through (grim_studio.panels.base.guard)."""

from __future__ import annotations

import logging
import threading

import pytest

from grim.errors import BundleError, GrimError, InputError, LoadError
from grim_studio.panels.base import error_body, error_title, guard


def test_a_failing_callback_becomes_a_notification_and_a_log_line(
    caplog: pytest.LogCaptureFixture,
) -> None:
    shown: list[tuple[str, str]] = []

    def boom(_: object) -> None:
        raise ZeroDivisionError("division by zero")

    wrapped = guard(boom, lock=threading.RLock(), notify=lambda t, b: shown.append((t, b)))
    with caplog.at_level(logging.ERROR, logger="grim_studio"):
        assert wrapped(object()) is None  # never raises
    assert shown == [
        ("Internal error", "ZeroDivisionError: division by zero (details are in the server log)")
    ]
    assert "boom" in caplog.text and "ZeroDivisionError" in caplog.text


def test_grim_errors_show_their_own_message() -> None:
    shown: list[tuple[str, str]] = []

    def refuse() -> None:
        raise BundleError("checksum mismatch for 'entries/a/arrays.npz'")

    guard(refuse, lock=threading.RLock(), notify=lambda t, b: shown.append((t, b)))()
    assert shown == [("Bundle refused", "checksum mismatch for 'entries/a/arrays.npz'")]


def test_results_pass_through_and_the_lock_is_held() -> None:
    lock = threading.RLock()

    def inside() -> bool:
        # RLock._is_owned is private; acquiring without blocking from another thread tells.
        got: list[bool] = []
        t = threading.Thread(target=lambda: got.append(lock.acquire(blocking=False)))
        t.start()
        t.join()
        return got == [False]

    assert guard(inside, lock=lock, notify=lambda t, b: None)() is True


@pytest.mark.parametrize(
    ("exc", "title"),
    [
        (LoadError("x.ply: not a cloud"), "Could not load the file"),
        (InputError("bad"), "Invalid input"),
        (GrimError("other"), "GRIM error"),
        (KeyError("k"), "Internal error"),
    ],
)
def test_error_titles_name_the_kind_of_problem(exc: BaseException, title: str) -> None:
    assert error_title(exc) == title
    assert error_body(exc)


def test_every_tab_has_its_own_hotkey_and_none_moves_the_camera():
    from grim_studio.panels.session import TABS

    keys = [t.key for t in TABS]
    assert len(set(keys)) == len(keys) and all(len(k) == 1 and k.isupper() for k in keys), keys
    assert not set(keys) & set("WASDQE"), keys  # viser moves the camera while these are held

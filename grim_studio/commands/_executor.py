"""The ``--executor`` / ``--ray-address`` / ``--workers`` options of the batch commands
(``memory add --from-folder``, ``memory refeaturize``, ``eval taskgrasp``) and the executor
they choose (:mod:`grim.executor`)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import click

from grim.errors import InputError

EXECUTOR_CHOICES = ("local", "ray")  # grim.executor.EXECUTORS, without importing it for --help


def executor_options(*, workers: bool = True) -> Callable[[Any], Any]:
    """Add ``--executor``, ``--ray-address`` and (unless the command has its own) ``--workers``
    (into ``executor``, ``ray_address``, ``workers``)."""

    def wrap(f: Any) -> Any:
        if workers:
            f = click.option(
                "--workers",
                type=click.IntRange(1, 256),
                default=1,
                show_default=True,
                help="Workers: processes (local; 1 = this process) or Ray actors (ray).",
            )(f)
        f = click.option(
            "--ray-address",
            default=None,
            metavar="ADDR",
            help="With --executor ray: the cluster to join (auto, HOST:6379, "
            "ray://HOST:10001) [default: start a local Ray].",
        )(f)
        return click.option(
            "--executor",
            type=click.Choice(EXECUTOR_CHOICES),
            default="local",
            show_default=True,
            help="Where the work runs: local processes, or a Ray cluster (needs the ray extra).",
        )(f)

    return wrap


@contextlib.contextmanager
def chosen_executor(executor: str, ray_address: str | None, workers: int) -> Iterator[Any]:
    """The executor the options name; a Ray instance it starts is shut down on exit."""
    if ray_address is not None and executor != "ray":
        raise InputError("--ray-address: only with --executor ray")
    from grim.executor import make_executor

    ex = make_executor(executor, workers=workers, address=ray_address)
    try:
        yield ex
    finally:
        close = getattr(ex, "close", None)
        if close is not None:
            close()

"""``grim-studio serve``: start the studio (a viser web UI) on a memory store."""

from __future__ import annotations

from pathlib import Path

import click

from grim_studio._guard import is_loopback
from grim_studio.commands._common import choose_memory, memory_option_with


@click.command("serve")
@memory_option_with(
    "Memory store folder [default: ./memory_store where it exists, else the shipped memory, "
    "read-only].",
    default=None,
)
@click.option(
    "--new",
    "new_store",
    is_flag=True,
    help="Create an empty memory store in --memory if it holds none (without --new a folder "
    "with no store is an error).",
)
@click.option(
    "--scene",
    type=click.Path(exists=True, path_type=Path),
    default=None,
    help="Scene cloud (.ply/.pcd/.npz/.npy) or RGB-D frame folder to open in every new tab.",
)
@click.option("--task", default="", help="Task text pre-filled in the Query tab.")
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Interface to bind; beyond loopback every request must carry a secret token.",
)
@click.option(
    "--port",
    type=click.IntRange(0, 65535),
    default=8080,
    show_default=True,
    help="TCP port (0: any free).",
)
@click.option(
    "--token",
    envvar="GRIM_STUDIO_TOKEN",
    default=None,
    help="Secret the studio's URL must carry [default: random when --host is not loopback; "
    "env GRIM_STUDIO_TOKEN].",
)
@click.option("--read-only", is_flag=True, help="Hide every control that writes to the memory.")
@click.option(
    "--examples",
    "examples_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Folder of example scenes for the Scene tab [default: a checkout's examples/scenes, "
    "else the shipped ones].",
)
@click.option(
    "--allow-path",
    "allow_paths",
    multiple=True,
    type=click.Path(exists=True, path_type=Path),
    help="A folder whose files the browser may load by path (repeatable); the examples, the "
    "memory folder and --scene always may, nothing else.",
)
@click.option(
    "--backbone",
    default=None,
    help="Image backbone for scene features [default: GRIM's offline default].",
)
@click.option(
    "--text-model", default=None, help="Task text encoder [default: GRIM's offline default]."
)
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="Torch device of the image backbone and text encoder, e.g. cuda or cuda:0.",
)
@click.option(
    "--preload/--no-preload",
    default=True,
    show_default=True,
    help="Load the models in the background at start, so the first query does not wait.",
)
def serve(
    memory_dir: Path | None,
    new_store: bool,
    scene: Path | None,
    task: str,
    host: str,
    port: int,
    token: str | None,
    read_only: bool,
    examples_dir: Path | None,
    allow_paths: tuple[Path, ...],
    backbone: str | None,
    text_model: str | None,
    device: str,
    preload: bool,
) -> None:
    """Start GRIM Studio: inspect every step of GRIM in the browser and teach it by clicking."""
    from grim.features import check_device
    from grim_studio import _resources
    from grim_studio.app import create_app
    from grim_studio.panels.scene import list_examples

    device = check_device(device, "--device")  # before the warning, the folders, the server
    memory = choose_memory(memory_dir, new=new_store, read_only=read_only)
    read_only = memory.read_only
    if examples_dir is None:
        examples_dir = _resources.example_scenes()
    if not is_loopback(host):
        click.echo(
            f"warning: binding {host}: anyone who can reach this machine and knows the token can"
            " use the studio"
            + ("" if read_only else " and change the memory (consider --read-only)"),
            err=True,
        )
    app = create_app(
        memory.path,
        scene=scene,
        task=task,
        host=host,
        port=port,
        token=token,
        read_only=read_only,
        examples_dir=examples_dir,
        allow_paths=allow_paths,
        backbone=backbone,
        text_model=text_model,
        device=device,
        preload_models=preload,
    )
    entries = app.memory.read(lambda store: len(store.ids()))
    click.echo(
        f"memory: {memory.path} ({'the shipped memory, ' if memory.shipped else ''}{entries} "
        f"entries{', read-only' if read_only else ''})"
    )
    if memory.shipped:
        click.echo(
            "  it is never written; to teach GRIM, copy it to a folder of your own "
            f"(cp -r {memory.path} DIR) and serve --memory DIR, or start empty with "
            "--memory DIR --new"
        )
    scenes = [p.name for p in list_examples(examples_dir)]
    click.echo(f"example scenes: {examples_dir} ({len(scenes)}: {', '.join(scenes) or 'none'})")
    click.echo(
        f"GRIM Studio: {app.url}  (memory {memory.path}{', read-only' if read_only else ''}; "
        "Ctrl-C stops)"
    )
    app.wait()

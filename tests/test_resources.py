"""Where the shipped data is found (grim_studio._resources), here in a checkout; an installed
wheel is covered by tests/test_wheel.py."""

from __future__ import annotations

from pathlib import Path

from grim import MemoryStore
from grim_studio import _resources

ROOT = Path(__file__).resolve().parents[1]


def test_a_checkout_finds_its_top_level_memory_and_scenes() -> None:
    assert _resources.is_checkout()
    memory = _resources.shipped_memory()
    assert memory is not None and memory.resolve() == (ROOT / "memory_store").resolve()
    assert len(MemoryStore(memory, create=False).ids()) == 40
    scenes = _resources.example_scenes()
    assert scenes.resolve() == (ROOT / "examples" / "scenes").resolve()
    assert (scenes / "mug_and_bowl" / "scene.json").is_file()


def test_a_checkout_memory_is_the_developers_to_write(tmp_path: Path) -> None:
    assert not _resources.is_installed_shipped_memory(ROOT / "memory_store")
    assert not _resources.is_installed_shipped_memory(tmp_path)

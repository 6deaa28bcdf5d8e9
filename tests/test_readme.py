"""The README tells the truth about what the scripts produced and how to start."""

from __future__ import annotations

import re
from pathlib import Path

from fixtures import load_script

ROOT = Path(__file__).resolve().parents[1]
update_readme = load_script("tools/update_readme.py")
FRAGMENTS, splice = update_readme.FRAGMENTS, update_readme.splice


def test_generated_fragments_in_the_readme_are_the_current_ones():
    readme = (ROOT / "README.md").read_text()
    for name in FRAGMENTS:
        fragment = (ROOT / "docs" / f"{name}.md").read_text()
        assert splice(readme, name, fragment) == readme, (
            f"README.md's {name} section is stale: run python tools/update_readme.py"
        )


def test_the_first_section_gives_exactly_the_two_set_up_commands():
    readme = (ROOT / "README.md").read_text()
    first_block = re.search(r"```bash\n(.*?)```", readme, re.S)
    assert first_block is not None
    commands = [line.split("#")[0].strip() for line in first_block.group(1).splitlines()]
    assert [c for c in commands if c] == ["make serve", "make test"]
    assert readme.index(first_block.group(0)) < readme.index("\n## ")


def test_ci_runs_exactly_make_test():
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    steps = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    assert steps[-1] == "make test"


def test_every_runtime_dependency_is_in_the_readme_table_and_nothing_else():
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[<>=!~;\[ ]", d, maxsplit=1)[0].strip().lower() for d in deps}
    readme = (ROOT / "README.md").read_text()
    table = readme.split("### Runtime dependencies", 1)[1].split("\n#", 1)[0]
    rows = re.findall(r"^\| (`[^|]+`) \|", table, re.M)
    listed = {n.strip("` ").lower() for row in rows for n in row.split(" / ")}
    assert listed == names, (
        f"README lists {sorted(listed - names)} extra, {sorted(names - listed)} missing"
    )

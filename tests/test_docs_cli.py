"""docs/cli.md documents every command and every flag that ``--help`` shows."""

import re

import click
import pytest

from conftest import ROOT
from geoanim.cli import cli

DOC = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")


def sections() -> dict:
    """``## title`` -> the text up to the next ``## `` heading."""
    parts = re.split(r"^## +(.+)$", DOC, flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts), 2)}


def flags(command: click.Command) -> set:
    out = set()
    for p in command.params:
        if isinstance(p, click.Option) and not p.hidden:
            out.update(p.opts)
            out.update(p.secondary_opts)
    return out


def documented(flag: str, text: str) -> bool:
    # the flag as a whole word: "--step" must not match inside "--steps"
    return re.search(r"(?<![\w-])" + re.escape(flag) + r"(?![\w-])", text) is not None


GLOBAL = sections().get("Global options", "")


def test_global_section_documents_group_flags():
    assert GLOBAL, "docs/cli.md needs a '## Global options' section"
    missing = sorted(f for f in flags(cli) if not documented(f, GLOBAL))
    assert not missing, f"group flags missing from 'Global options': {missing}"


@pytest.mark.parametrize("name", sorted(cli.commands))
def test_every_flag_of_a_command_is_documented(name):
    sec = sections().get(f"geoanim {name}")
    assert sec is not None, f"docs/cli.md has no '## geoanim {name}' section"
    missing = sorted(f for f in flags(cli.commands[name]) if not documented(f, sec)
                     and not documented(f, GLOBAL))
    assert not missing, f"geoanim {name}: flags missing from its section of docs/cli.md: {missing}"
    # and at least one example line of the command
    assert re.search(rf"^(\$ )?geoanim {name}\b", sec, flags=re.M), f"no example of geoanim {name}"


def test_documented_flags_exist():
    """A flag in a command's table that the command does not have is a stale doc."""
    for name, cmd in cli.commands.items():
        sec = sections()[f"geoanim {name}"]
        known = flags(cmd) | flags(cli)
        for row in re.findall(r"^\| `([^`]+)`", sec, flags=re.M):
            for f in re.findall(r"(?<![\w-])(--?[a-zA-Z][\w-]*)", row):
                assert f in known, f"docs/cli.md documents {f} for geoanim {name}, which has no such flag"


def test_exit_statuses_documented():
    sec = sections().get("Exit status", "")
    for status in ("0", "1", "2"):
        assert re.search(rf"^\| {status} \|", sec, flags=re.M), f"exit status {status} not documented"


def test_readme_links_and_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for doc in ("cli.md", "format.md", "geodesic.md", "evaluate.md", "results.md", "bvh.md", "gltf.md"):
        assert f"docs/{doc}" in readme, f"README does not link docs/{doc}"
    assert "pip install '.[test]' && pytest -n 2 --dist loadfile" in readme
    assert "## Results" in readme
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    # CI runs README's set-up commands, read from README.md by .ci/readme_check
    assert "bash .ci/readme_check" in ci
    assert "README.md" in (ROOT / ".ci" / "readme_check").read_text(encoding="utf-8")

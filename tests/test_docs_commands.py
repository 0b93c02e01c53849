"""Every ``gift`` command line in the README and docs/ uses options the command has, under
their current names (an old spelling is a hidden alias: the docs must not teach it)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest

from giftcli.cli import cli

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def command_lines(page: Path) -> list[tuple[int, str]]:
    """``(line number, command)`` of each command that runs ``gift`` in a shell block
    (```` ```sh ````), continuation lines joined."""
    found, shell, pending = [], False, ""
    for number, line in enumerate(page.read_text().splitlines(), 1):
        if line.startswith("```"):
            shell = line.strip() in ("```sh", "```bash")
            continue
        if not shell:
            continue
        pending += line.split(" # ")[0].strip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        if pending.startswith("gift "):
            found.append((number, pending))
        pending = ""
    return found


def options_of(words: list[str]) -> tuple[click.Command, list[str]]:
    """The command that ``gift WORDS`` runs, and the options given to it."""
    command: click.Command = cli
    rest = list(words)
    while isinstance(command, click.Group) and rest and not rest[0].startswith("-"):
        command = command.get_command(click.Context(command), rest.pop(0))
        assert command is not None, words
    return command, [w.split("=")[0] for w in rest if re.match(r"--?[a-z]", w)]


CASES = [(page, n, line) for page in PAGES for n, line in command_lines(page)]


def test_the_docs_have_command_lines():
    assert len(CASES) > 20 and {p.name for p, _, _ in CASES} >= {"README.md", "usage.md"}


@pytest.mark.parametrize("page, number, line", CASES, ids=[f"{p.name}:{n}" for p, n, _ in CASES])
def test_documented_options_exist(page, number, line):
    command, given = options_of(shlex.split(line)[1:])
    known = {
        opt
        for param in command.params
        if isinstance(param, click.Option) and not param.hidden
        for opt in (*param.opts, *param.secondary_opts)
    } | {"-h", "--help"}
    unknown = [opt for opt in given if opt not in known]
    assert not unknown, f"{page.name}:{number}: {line}\n  not options of it: {unknown}"

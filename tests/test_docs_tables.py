"""docs/deploy.md's table of rights is the ACL's own (protocol.access.grants), not a copy
that drifts: each user's row is rebuilt from the grants and must stand in the page."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from deploy.cli import build_parser
from protocol.access import LAUNCHER, OPERATOR, WORLD, Principal, grants

DEPLOY_MD = Path(__file__).resolve().parents[1] / "docs" / "deploy.md"
_SAMPLE_ID = 7  # an agent's rows are written for "its ids", as <i>


def _cell(keys: tuple[str, ...], suffix: str = "") -> str:
    if not keys:
        return "—"
    cell = ", ".join(f"`{k.replace(f'/{_SAMPLE_ID}', '/<i>')}`" for k in keys)
    return cell + suffix


def _row(user: str, principal: Principal) -> str:
    g = grants(principal)
    assert g is not None
    suffix = " for its ids" if principal.kind == "agent" else ""
    cells = (
        f"`{user}`",
        _cell(g.publish, suffix),
        _cell(g.subscribe),
        _cell(g.tokens),
        _cell(g.watch),
    )
    return "| " + " | ".join(cells) + " |"


def test_the_deploy_page_lists_every_users_rights_as_the_acl_grants_them() -> None:
    text = DEPLOY_MD.read_text(encoding="utf-8")
    users = {
        "world": Principal(WORLD),
        "agent-<ids>": Principal("agent", (_SAMPLE_ID,)),
        "launcher": Principal(LAUNCHER),
        "operator": Principal(OPERATOR),
    }
    for user, principal in users.items():
        row = _row(user, principal)
        assert row in text, f"docs/deploy.md is stale for `{user}`; its row should read:\n{row}"


README_MD = DEPLOY_MD.parents[1] / "README.md"


def _synopsis(command: str) -> set[str]:
    """The long flags the README's "Command line" block gives for `swarm <command>`."""
    text = README_MD.read_text(encoding="utf-8")
    block = text.split("## Command line", 1)[1].split("```", 2)[1]
    lines, inside = [], False
    for line in block.splitlines():
        if line.startswith("swarm "):
            inside = line.split()[1] == command
        if inside:
            lines.append(line.split("#", 1)[0])
    return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", "\n".join(lines)))


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _flags(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings if s.startswith("--")} - {"--help"}


def _parser_flags(command: str, extra: frozenset[str] = frozenset()) -> set[str]:
    return _flags(_subcommands(build_parser(extra))[command])


def _event_flags() -> set[str]:
    events = _subcommands(_subcommands(build_parser(frozenset({"inject"})))["inject"])
    return set().union(*(_flags(p) for p in events.values()))


def test_the_readme_synopsis_of_swarm_run_has_every_flag_and_no_other() -> None:
    given, real = _synopsis("run"), _parser_flags("run")
    assert given - real == set(), f"README names flags swarm run does not have: {given - real}"
    # -v/--verbose is common to every command and written once as -v.
    assert real - given - {"--verbose"} == set(), f"README lacks: {real - given - {'--verbose'}}"


@pytest.mark.parametrize(
    "command",
    ["inject", "report", "compare", "keygen", "study", "router", "users", "world", "agent"],
)
def test_the_readme_synopsis_names_only_flags_the_command_has(command: str) -> None:
    given = _synopsis(command)
    real = _parser_flags(command, extra=frozenset({command}))
    if command == "inject":  # its events' own flags (`blackout --ids`, `loss --model`)
        real |= _event_flags()
    assert given, f"the README gives no synopsis of swarm {command}"
    assert given - real == set(), f"README names flags swarm {command} lacks: {given - real}"

"""docs/deploy.md's table of rights is the ACL's own (protocol.access.grants), not a copy
that drifts: each user's row is rebuilt from the grants and must stand in the page."""

from __future__ import annotations

from pathlib import Path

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

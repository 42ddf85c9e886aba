"""The zygote: started before anything heavy is imported, and preloading what the agents
need, so that a forked agent imports nothing more.

A module an agent imports after the fork is imported once per agent process (~10 ms of
CPU each for protocol.access, ×100 at 100 robots) instead of once in the zygote. The
check runs an agent role the way a forked child does, in a fresh interpreter that has
done what the zygote does before its first fork (PRELOAD, then the warm-up with the
run's config), through a real router on loopback: it opens its
session, subscribes, waits for a world that never comes and ends on its world timeout.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.config import config_from_dict, resolve
from protocol.transport import EmbeddedRouter

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import importlib, json, sys
from deploy.zygote import PRELOAD, _warm_up
for name in PRELOAD:
    importlib.import_module(name)
_warm_up(sys.argv[2])  # as the launcher has the zygote do before the first fork
before = set(sys.modules)
from deploy.roles import RoleSpec, run_role
spec = RoleSpec.agents(sys.argv[1], sys.argv[2], [sys.argv[3]], [0, 1], world_timeout=0.5)
try:
    run_role(spec)
    ended = "returned"
except TimeoutError as exc:
    ended = "no world" if "no world" in str(exc) else repr(exc)
print(json.dumps({"ended": ended, "imported": sorted(set(sys.modules) - before)}))
"""


def test_an_agent_imports_nothing_the_zygote_did_not_preload(tmp_path: Path) -> None:
    cfg = resolve(config_from_dict({"world": {"robots": 2, "seed": 1}}, name="zygote"))
    config = tmp_path / "config.json"
    config.write_text(cfg.to_json())
    env = {k: v for k, v in os.environ.items() if k != "LMST_SWARM_PARENT"}
    with EmbeddedRouter() as router:
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, cfg.run_id, str(config), router.endpoint],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["ended"] == "no world", out  # it got as far as waiting for the world
    assert out["imported"] == [], f"import these in the zygote (PRELOAD): {out['imported']}"


def test_the_console_script_starts_the_zygote_before_any_heavy_import() -> None:
    # deploy.entry spawns the zygote with only the standard library loaded: its ~0.6 s
    # of imports then overlap with the launcher's own from the start.
    code = (
        "import sys, deploy.entry, deploy.zygote; "
        "print([m for m in sys.modules if m.split('.')[0] in "
        "('numpy', 'zenoh', 'protocol', 'agents', 'world', 'scipy', 'numba') "
        "or m in ('deploy.roles', 'deploy.cli', 'deploy.children')])"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize(
    ("argv", "run_argv", "forks"),
    [
        ([], ["run"], True),
        (["--robots", "5"], ["run", "--robots", "5"], True),
        (["-v", "run"], ["-v", "run"], True),
        (["run", "--backend", "inproc"], ["run", "--backend", "inproc"], False),
        (["run", "--help"], ["run", "--help"], False),
        (["study", "x.toml"], ["study", "x.toml"], False),
        (["-h"], ["-h"], False),
        # A region with negative coordinates is the option's value, not an option.
        (
            ["inject", "blackout", "--region", "-5,-5,5,5"],
            ["inject", "blackout", "--region=-5,-5,5,5"],
            False,
        ),
        (
            ["inject", "blackout", "--region", "--for"],
            ["inject", "blackout", "--region", "--for"],
            False,
        ),
    ],
)
def test_which_commands_start_a_zygote(argv: list[str], run_argv: list[str], forks: bool) -> None:
    from deploy.entry import normalise_argv, wants_zygote

    assert normalise_argv(argv) == run_argv
    assert wants_zygote(run_argv) is forks


def test_a_ctrl_c_while_the_cli_is_imported_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """Ctrl-C in the first second of `swarm ...` lands while deploy.cli is imported:
    one line and status 130 (it was a KeyboardInterrupt traceback)."""
    import sys
    import types

    from deploy.entry import main

    class Importing(types.ModuleType):
        def __getattr__(self, name: str) -> object:
            raise KeyboardInterrupt

    monkeypatch.setitem(sys.modules, "deploy.cli", Importing("deploy.cli"))
    assert main(["report", "somewhere"]) == 130
    assert capsys.readouterr().err == "swarm: interrupted while starting\n"

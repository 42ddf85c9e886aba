"""Test-session setup: a private controller cache, so tests never touch ~/.cache; and
Hypothesis derandomised under CI (``CI`` set, as `.ci/run` does): CI checks the same
examples every run, while a developer's runs keep exploring new ones."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session", autouse=True)
def _private_controller_cache(tmp_path_factory: pytest.TempPathFactory):
    """Every process the tests start compiles into (and shares) one temporary cache."""
    old = os.environ.get("LMST_SWARM_CACHE")
    os.environ["LMST_SWARM_CACHE"] = str(tmp_path_factory.mktemp("controller-cache"))
    yield
    if old is None:
        os.environ.pop("LMST_SWARM_CACHE", None)
    else:
        os.environ["LMST_SWARM_CACHE"] = old


@pytest.fixture(autouse=True)
def _environment_restored() -> Iterator[None]:
    """Each test leaves ``os.environ`` as it found it. `swarm agent` and `swarm run`,
    called in this process, set ZENOH_RUNTIME before their first session, as their own
    processes must; every later subprocess inherited it: a flooder whose router ran on
    the agents' one-thread runtime took 35-50 s over a flood of 1 s and dropped most of
    it (tests/test_flood.py failed after tests/test_cli_errors.py)."""
    saved = dict(os.environ)
    yield
    if os.environ != saved:
        os.environ.clear()
        os.environ.update(saved)

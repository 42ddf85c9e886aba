"""User errors on the `swarm` command line: one line `swarm <cmd>: ...` on stderr and
exit status 2, never a traceback (a run that cannot start is status 1). Every command
is called in-process through deploy.cli.main and fails before any process starts."""

from __future__ import annotations

import json
import os
import stat
import time
from pathlib import Path

import pytest

from deploy.cli import build_parser, config_from_args, main
from protocol.keys import MAX_ROBOTS, parse_ids

CONNECT = "tcp/127.0.0.1:7447"
SMALL = ["--robots", "3", "--duration", "1"]
RUN = ["run", "--backend", "inproc", "--no-figures", "--quiet", *SMALL]


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # default run directories land here, if any


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], code: int = 2) -> str:
    """Run ``swarm argv``: it must return ``code`` with one `swarm <cmd>:` line on stderr."""
    try:
        got = main(argv)
    except SystemExit as exc:  # argparse's own usage errors (status 2)
        got = exc.code
    err = capsys.readouterr().err
    assert got == code, err
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith(f"swarm {argv[0]}"), err
    return err


def _key(tmp_path: Path) -> Path:
    assert main(["keygen", str(tmp_path / "swarm.key")]) == 0
    return tmp_path / "swarm.key"


# --- 1: --config ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "content",
    [None, "dir", '{"world": ', b"\x80\x81\xff\x00", "{}", "[]", '{"world": 5}', "null"],
)
def test_a_bad_config_file_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | bytes | None
) -> None:
    path = tmp_path / "config.json"
    if content == "dir":
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    err = _fails(["run", "--backend", "inproc", "--config", str(path)], capsys)
    assert f"--config {path}" in err


def _config_file(tmp_path: Path) -> Path:
    cfg = config_from_args(build_parser().parse_args(RUN))
    path = tmp_path / "config.json"
    path.write_text(cfg.to_json())
    return path


def test_flags_that_change_the_config_are_refused_with_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _config_file(tmp_path)
    argv = ["run", "--backend", "inproc", "--config", str(path), "--duration", "5"]
    err = _fails([*argv, "--robots", "4", "--scenario", "paper"], capsys)
    assert "--duration" in err and "--robots" in err and "--scenario" in err
    # the study's case command repeats the config's backend: that changes nothing
    cfg = config_from_args(build_parser().parse_args(argv[:5]))
    assert cfg.world.duration == 1.0 and len(cfg.robots) == 3


# --- 2: id ranges are bounded -----------------------------------------------------------


def test_parse_ids_bounds_a_range_before_building_it() -> None:
    assert parse_ids(f"0-{MAX_ROBOTS - 1}") == list(range(MAX_ROBOTS))
    t0 = time.perf_counter()
    for bad in ("0-99999999999", str(MAX_ROBOTS), "3,99999999999999999999"):
        with pytest.raises(ValueError, match=str(MAX_ROBOTS)):
            parse_ids(bad)
    with pytest.raises(ValueError, match="repeat"):
        parse_ids(",".join([f"0-{MAX_ROBOTS - 1}"] * 2000))
    assert time.perf_counter() - t0 < 2.0


@pytest.mark.parametrize(
    "argv",
    [
        ["inject", "--run-id", "x", "--insecure", "blackout", "--ids", "0-99999999999"],
        ["inject", "--run-id", "x", "--insecure", "partition", "--groups", "0-4/5-99999999999"],
        ["users", "d", "--agents", "0-99999999999"],
        ["agent", "--connect", CONNECT, "--insecure", *SMALL, "--ids", "0-99999999999"],
    ],
)
def test_huge_id_ranges_are_clear_errors(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert str(MAX_ROBOTS) in _fails(argv, capsys)


def test_keygen_huge_id_range(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    key = _key(tmp_path)
    capsys.readouterr()
    err = _fails(["keygen", "k", "--from", str(key), "--ids", "0-99999999999"], capsys)
    assert str(MAX_ROBOTS) in err and not Path("k").exists()


# --- 3: run, world, agent environment ---------------------------------------------------


def _bad_files(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "text").write_text("not a key\n")
    (tmp_path / "binary").write_bytes(b"\x80\xff\x00\x81" * 8)
    (tmp_path / "adir").mkdir()
    return {
        "missing": tmp_path / "missing",
        "text": tmp_path / "text",
        "binary": tmp_path / "binary",
        "dir": tmp_path / "adir",
    }


@pytest.mark.parametrize("which", ["missing", "text", "binary", "dir"])
def test_run_world_agent_refuse_a_bad_swarm_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], which: str
) -> None:
    key = str(_bad_files(tmp_path)[which])
    for argv in (
        [*RUN, "--swarm-key", key],
        ["world", "--connect", CONNECT, *SMALL, "--swarm-key", key],
        ["agent", "--connect", CONNECT, *SMALL, "--swarm-key", key],
    ):
        assert key in _fails(argv, capsys)
    assert not Path("runs").exists()  # nothing written


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--connect", "garbage"], "garbage"),
        (["--tls-ca", "/nonexistent"], "/nonexistent"),
        (["--clock", "realtime"], "sim clock only"),
        (["--out", "afile"], "afile"),
        (["--out", "afile/sub"], "afile/sub"),
        (["--out", "/proc/swarm-no-such/run"], "/proc/swarm-no-such/run"),
    ],
)
def test_run_refuses_a_bad_environment(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], words: str
) -> None:
    (tmp_path / "afile").write_text("x")
    assert words in _fails([*RUN, *extra], capsys)
    assert (tmp_path / "afile").read_text() == "x"


def test_an_unreachable_router_is_a_run_that_cannot_start(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Status 1 (the command line is fine, the run could not start), one line naming
    the endpoint (the zenoh client gives up after its 5 s connect timeout)."""
    argv = ["run", "--connect", "tcp/127.0.0.1:1", "--controller", "consensus", "--insecure"]
    err = _fails([*argv, "--no-figures", "--quiet", *SMALL, "--out", "r"], capsys, code=1)
    assert "tcp/127.0.0.1:1" in err.strip().splitlines()[-1]
    # --insecure, loudly (SPEC §10): on the terminal, under --quiet too.
    assert "swarm run: authentication is OFF (--insecure)" in err, err


@pytest.mark.parametrize(
    "argv, words",
    [
        (["world", "--insecure", "--connect", CONNECT, "--ready-timeout", "-5"], "--ready-timeout"),
        (
            ["world", "--insecure", "--connect", CONNECT, "--ready-timeout", "nan"],
            "--ready-timeout",
        ),
        (["agent", "--insecure", "--connect", CONNECT, "--world-timeout", "0"], "--world-timeout"),
        (["world", "--insecure", "--connect", "garbage"], "garbage"),
        (["agent", "--insecure", "--connect", "udp/"], "udp/"),
        (["world", "--insecure", "--connect", CONNECT, "--tls-ca", "/nonexistent"], "/nonexist"),
        (["agent", "--insecure", "--connect", CONNECT, "--credentials", "/nonexistent"], "/non"),
        (["world", "--insecure", "--connect", CONNECT, "--out", "afile"], "afile"),
    ],
)
def test_world_and_agent_refuse_bad_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], words: str
) -> None:
    (tmp_path / "afile").write_text("x")
    assert words in _fails([*argv, *SMALL], capsys)
    assert not Path("runs").exists()


@pytest.mark.parametrize(
    ("role", "user", "ids", "words"),
    [
        ("agent", "agent-0-2", "3-4", "acts for robots 0-2 only, not for 3-4 of --ids 3-4"),
        ("agent", "agent-0-2", "1-3", "acts for robots 0-2 only, not for 3 of --ids 1-3"),
        ("agent", "world", "0", "user 'world' is not an agent process's"),
        ("world", "agent-0-2", "", "user 'agent-0-2' is not the world's"),
    ],
)
def test_credentials_of_another_process_are_refused_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], role: str, user: str, ids: str, words: str
) -> None:
    """Under the swarm's naming (swarm users) the router's --acl would let such a role
    do nothing it must: agent-0-2's credentials for robots 3-4 made the world wait for
    robots "not present", with no word of the credentials."""
    from protocol.access import Credentials, write_credentials

    cred = write_credentials(tmp_path / "c.cred", Credentials.generate(user))
    argv = [role, "--insecure", "--connect", CONNECT, "--credentials", str(cred)]
    argv += ["--robots", "5", "--duration", "1"]
    if role == "agent":
        argv += ["--ids", ids]
    else:
        argv += ["--out", str(tmp_path / "out")]
    assert words in _fails(argv, capsys)


@pytest.mark.parametrize("user", ["agent-0", "world"])
def test_inject_with_credentials_that_are_not_the_operators_is_refused_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], user: str
) -> None:
    """A router with --acl lets only the operator publish ctl/inject: another process's
    credentials waited out the timeout, then said no acknowledgement came."""
    from protocol.access import Credentials, write_credentials

    cred = write_credentials(tmp_path / "c.cred", Credentials.generate(user))
    argv = ["inject", "--run-id", "x", "--insecure", "--connect", CONNECT]
    err = _fails([*argv, "--credentials", str(cred), "kill", "1"], capsys)
    assert f"--credentials: user {user!r} is not the operator's (user 'operator'" in err, err


@pytest.mark.parametrize("run_id", ["tf-dot.x", "x" * 65, "a b"])
def test_a_run_id_is_taken_as_given_or_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_id: str
) -> None:
    """`--run-id tf-dot.x` became `tf-dot_x` (and 65 characters were cut to 64) without a
    word; `swarm inject --run-id tf-dot.x` then found no run."""
    err = _fails([*RUN, "--run-id", run_id, "--out", str(tmp_path / "o")], capsys)
    assert f"run_id: must match [A-Za-z0-9_-]{{1,64}}, got {run_id!r}"[:70] in err, err
    assert not (tmp_path / "o").exists()


def test_a_run_directory_that_cannot_be_written_is_one_line_and_status_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The run's key cannot be written (here swarm.key is a directory; a full disk did
    the same): one line, status 1 and a metrics.json that says why. It was a 30-line
    traceback from write_key_file, with no metrics.json."""
    import json

    out = tmp_path / "run"
    (out / "swarm.key").mkdir(parents=True)
    argv = ["run", "--no-figures", "--quiet", *SMALL, "--out", str(out)]
    err = _fails(argv, capsys, code=1)
    assert f"swarm run: FAILED: {out}: [Errno 21] Is a directory" in err, err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False and "Is a directory" in metrics["incomplete_reason"]


def test_a_scenario_directory_and_empty_ids_are_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _fails([*RUN, "--scenario", str(tmp_path), "--out", str(tmp_path / "o")], capsys)
    assert f"scenario: {tmp_path} is a directory, not a scenario file" in err
    # --ids '' was taken for every robot
    err = _fails(["agent", "--ids", "", "--connect", CONNECT, *SMALL], capsys)
    assert "--ids: empty" in err


def test_a_run_into_a_study_directory_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """It used to write its outputs among the study's files (and a second run moved the
    whole study aside)."""
    (tmp_path / "study.toml").write_text("seeds = 2\n")
    err = _fails([*RUN, "--out", str(tmp_path)], capsys)
    assert f"--out {tmp_path}: holds a study (study.toml)" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.toml"]


@pytest.mark.parametrize("role", ["world", "agent"])
def test_world_and_agent_that_cannot_join_their_router_say_so_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], role: str
) -> None:
    """No router at --connect: status 1 and `swarm <role>: could not connect to ...`,
    as `swarm run` says it, not a traceback of the role. The world then leaves a
    metrics.json that says why, as `swarm run` does."""
    out = tmp_path / "run"
    argv = [role, "--swarm-key", str(_key(tmp_path)), "--connect", "tcp/127.0.0.1:1"]
    capsys.readouterr()
    err = _fails(
        [*argv, "--run-id", "nobody", *SMALL, *(["--out", str(out)] * (role == "world"))],
        capsys,
        code=1,
    )
    lines = err.strip().splitlines()
    assert "Traceback" not in err
    named = next(line for line in lines if "tcp/127.0.0.1:1" in line)
    assert named.startswith(f"swarm {role}: ")
    if role == "world":
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["complete"] is False and "tcp/127.0.0.1:1" in metrics["incomplete_reason"]


# --- 4: keygen and users targets --------------------------------------------------------


def test_keygen_never_overwrites_the_swarm_key_it_derives_from(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    key = _key(tmp_path)
    before = key.read_text()
    (tmp_path / "alias.key").symlink_to(key)
    for source in (key, tmp_path / "alias.key"):
        argv = ["keygen", "--force", "--from", str(source), "--ids", "0-2", str(key)]
        assert "--from reads" in _fails(argv, capsys)
    assert key.read_text() == before


def test_users_checks_every_target_before_writing_any(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "access" / "operator.cred").mkdir(parents=True)
    err = _fails(["users", "access", "--agents", "0-3"], capsys)
    assert "operator.cred" in err
    assert sorted(p.name for p in (tmp_path / "access").iterdir()) == ["operator.cred"]
    assert "empty" in _fails(["users", "", "--agents", "0-3"], capsys)
    # a user twice is refused before the directory is made (it was left behind, empty)
    argv = ["users", str(tmp_path / "new"), "--agents", "0-3", "--router", "m", "--router", "m"]
    assert "router-m given twice" in _fails(argv, capsys)
    assert not (tmp_path / "new").exists()


def test_keygen_refuses_what_is_not_a_regular_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o644)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # the old code's write never blocks
    try:
        for target in (fifo, tmp_path):
            assert "not a regular file" in _fails(["keygen", str(target), "--force"], capsys)
        assert os.read(reader, 100) == b""  # nothing was written into it
    finally:
        os.close(reader)
    assert stat.S_IMODE(fifo.stat().st_mode) == 0o644  # nor chmod-ed


@pytest.mark.parametrize("target", ["afile/k.key", "/proc/swarm-no-such/k.key"])
def test_keygen_and_users_to_an_unwritable_place(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], target: str
) -> None:
    (tmp_path / "afile").write_text("x")
    assert target in _fails(["keygen", target], capsys)
    users_dir = str(Path(target).parent)
    assert users_dir in _fails(["users", users_dir, "--agents", "0-3"], capsys)


def test_keygen_ids_need_from_and_from_needs_ids(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    key = _key(tmp_path)
    capsys.readouterr()
    assert "--ids" in _fails(["keygen", "robots.key", "--ids", "0-3"], capsys)
    assert "--ids" in _fails(["keygen", "robots.key", "--from", str(key)], capsys)
    assert not Path("robots.key").exists()


def test_users_refuses_overlapping_agents(capsys: pytest.CaptureFixture[str]) -> None:
    err = _fails(["users", "d", "--agents", "0-3", "--agents", "2-5"], capsys)
    assert "0-3" in err and "2-5" in err and "2-3" in err
    assert not Path("d").exists()


# --- 5: user errors are status 2 with the prefix ---------------------------------------


@pytest.mark.parametrize(
    "argv, words",
    [
        (["world", "--connect", CONNECT, *SMALL], "--swarm-key"),
        (["agent", "--connect", CONNECT, *SMALL], "--swarm-key"),
        (["agent", "--connect", CONNECT, "--insecure", *SMALL, "--ids", "5-1"], "--ids"),
        (["agent", "--connect", CONNECT, "--insecure", *SMALL, "--ids", "2-4"], "no such robot"),
        (["router", "--listen", "garbage"], "--listen"),
        (["router", "--listen", "udp/127.0.0.1:7447"], "--listen"),
        (["router", "--listen", "tcp/999.0.0.1:17447"], "999.0.0.1 is not an IPv4 address"),
        ([*RUN, "--insecure", "--swarm-key", "k.key"], "--swarm-key k.key and --insecure"),
        ([*RUN, "--secure"], "--secure is the embedded router's: not with --backend inproc"),
        (
            ["world", "--connect", CONNECT, "--insecure", "--swarm-key", "k.key", *SMALL],
            "--swarm-key k.key and --insecure",
        ),
        (["router", "--connect", "tcp/999.0.0.1:1"], "999.0.0.1 is not an IPv4 address"),
        (
            ["router", "--listen", "tcp/127.0.0.1:0", "--tls-cert", "c.pem", "--tls-key", "k.pem"],
            "--tls-cert, --tls-key: for tls/ endpoints, and neither --listen tcp/127.0.0.1:0",
        ),
        (["report", "/nonexistent-run"], "/nonexistent-run"),
        (["inject", "--run-id", "x", "--insecure", "--connect", "garbage", "kill", "1"], "garbage"),
        (
            ["inject", "--run-id", "x", "--insecure", "--credentials", "/nonexist", "kill", "1"],
            "/n",
        ),
        (["inject", "--run-id", "x", "--insecure", "--tls-ca", "/nonexist", "kill", "1"], "/non"),
    ],
)
def test_user_errors_are_status_2_with_the_prefix(
    capsys: pytest.CaptureFixture[str], argv: list[str], words: str
) -> None:
    assert words in _fails(argv, capsys)


# --- 6: studies -------------------------------------------------------------------------

STUDY = ["study", "--backend", "inproc", "--quiet", *SMALL, "--out", "st"]


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--sweep", "seed=1,1"], "seed"),
        (["--sweep", "controller=safe,safe"], "controller"),
        (["--sweep", "world.beacon_period=1,1.0"], "world.beacon_period"),
        (["--seeds", "2,2"], "seeds"),
        (["--executor", "dask", "--scheduler", "garbage"], "garbage"),
        (["--jobs", "0"], "jobs: must be >= 1"),
        (["--sweep", "world.v_init=[1,inf]"], "world.v_init"),
        (["--sweep", "clock=realtime,sim"], "sim clock only"),  # refused before any case runs
    ],
)
def test_study_refuses_bad_sweeps(
    capsys: pytest.CaptureFixture[str], extra: list[str], words: str
) -> None:
    assert words in _fails([*STUDY, *extra], capsys)
    assert not Path("st/cases").exists()


def test_repeated_values_name_the_key_and_value(capsys: pytest.CaptureFixture[str]) -> None:
    err = _fails([*STUDY, "--sweep", "controller=safe,consensus,safe"], capsys)
    assert "controller" in err and "safe" in err and "consensus" not in err


@pytest.mark.parametrize(
    "text", ["set = 5\n", "sweep = [1, 2]\n", "[sweep]\nseed = [3, 3]\n", "sweep = 'x'\n"]
)
def test_study_file_of_the_wrong_shape(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str
) -> None:
    (tmp_path / "s.toml").write_text(text)
    assert "s.toml" in _fails(["study", "--file", "s.toml", "--out", "st"], capsys)


def test_study_out_that_is_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "afile").write_text("x")
    for out in ("afile", "afile/sub"):
        assert out in _fails([*STUDY[:-1], out], capsys)
    assert (tmp_path / "afile").read_text() == "x"


# --- inputs that are not regular files ------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        [*RUN, "--swarm-key", "{bad}"],
        ["run", "--config", "{bad}"],
        [*RUN, "--scenario", "{bad}"],
        ["router", "--listen", "tcp/127.0.0.1:0", "--auth", "{bad}"],
        ["study", "--file", "{bad}"],
        ["inject", "--run-id", "r1", "--swarm-key", "{bad}", "kill", "1"],
        ["inject", "--run-id", "r1", "--insecure", "channel", "--file", "{bad}"],
    ],
)
@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_an_input_that_is_a_fifo_or_a_device_is_refused_unread(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], kind: str
) -> None:
    """A key, users, config, scenario, study or channel file that is a FIFO (read_text
    waited for a writer for ever) or a device (/dev/zero: read until memory ran out)."""
    if kind == "fifo":
        bad = tmp_path / "pipe"
        os.mkfifo(bad)
    else:
        bad = Path("/dev/zero")
    err = _fails([str(bad) if a == "{bad}" else a for a in argv], capsys)
    assert "not a regular file" in err, err


def test_read_text_file_bounds_what_it_reads(tmp_path: Path) -> None:
    from protocol.files import read_text_file

    path = tmp_path / "big.toml"
    path.write_text("x" * 101)
    assert read_text_file(path, limit=101) == "x" * 101
    with pytest.raises(OSError, match="larger than 100 bytes"):
        read_text_file(path, limit=100)
    with pytest.raises(IsADirectoryError):
        read_text_file(tmp_path)

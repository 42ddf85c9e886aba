"""The live view: `swarm run --live PORT` serves the recording's channels over the
Foxglove WebSocket protocol from the world process, and a loopback client completes the
handshake (the subprotocol foxglove-sdk speaks, serverInfo, advertise), subscribes to
the scene and receives SceneUpdate frames; the server stops when the world ends.

Frames are waited on with timeouts, never fixed sleeps. foxglove-sdk 0.30 speaks
``foxglove.sdk.v1`` (the framing of ``foxglove.websocket.v1``: JSON control messages,
binary opcode 1 message data and opcode 2 time) and refuses a client that offers only
``foxglove.websocket.v1``, so the client offers both and must get the SDK's.
"""

from __future__ import annotations

import base64
import copy
import json
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from contextlib import suppress
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

websockets_sync = pytest.importorskip("websockets.sync.client")
from websockets.exceptions import ConnectionClosed  # noqa: E402

from deploy.cli import LIVE_PORT, build_parser, cmd_run  # noqa: E402
from deploy.config import config_from_dict, resolve  # noqa: E402
from deploy.launcher import role_specs  # noqa: E402
from deploy.roles import RoleSpec  # noqa: E402
from world.core import setup_from_config  # noqa: E402
from world.recording import LIVE_STOP_TIMEOUT_S, TOPICS, Recording  # noqa: E402
from world.tick import TickRecord  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]

SIX = """
name = "six"
[world]
robots = 6
area = [6.0, 6.0]
seed = 3
duration = {duration}
beacon_period = 0.5
control_period = 0.1
v_init = [0.2, 0.6]
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Client:
    """A Foxglove WebSocket client on loopback (websockets' sync client)."""

    def __init__(self, port: int, deadline: float, alive=lambda: True) -> None:  # type: ignore[no-untyped-def]
        # The server comes up when the world attaches its recording: retry until then.
        while True:
            try:
                # Entered as a context manager would be (closed by close()).
                self.ws = websockets_sync.connect(
                    f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None
                ).__enter__()
                break
            except (ConnectionRefusedError, OSError):
                if time.monotonic() > deadline or not alive():
                    raise
                time.sleep(0.05)  # polling a port with a deadline, not a fixed wait
        self.channels: dict[str, dict] = {}
        self.times: list[int] = []

    def handshake(self, topics: set[str], timeout: float = 30.0) -> dict:
        """serverInfo, then advertise messages until every topic of ``topics`` is known."""
        assert self.ws.subprotocol == "foxglove.sdk.v1"
        info = json.loads(self.ws.recv(timeout=timeout))
        assert info["op"] == "serverInfo", info
        deadline = time.monotonic() + timeout
        while not topics <= set(self.channels):
            frame = self.ws.recv(timeout=max(deadline - time.monotonic(), 0.01))
            if not isinstance(frame, str):  # the server's time may come before the last
                self._binary(frame)  # advertisement
                continue
            msg = json.loads(frame)
            if msg["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in msg["channels"]})
        return info

    def _binary(self, frame: bytes) -> tuple[int, int, bytes] | None:
        """A time frame is kept in ``times``; a message data frame is returned as
        (subscription id, log time ns, payload)."""
        if frame[0] == 2:  # time
            self.times.append(struct.unpack_from("<Q", frame, 1)[0])
        elif frame[0] == 1:  # message data
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            return sub, log_time, frame[13:]
        return None

    def subscribe(self, topics: list[str]) -> dict[int, str]:
        subs = {k + 1: topic for k, topic in enumerate(topics)}
        self.ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": k, "channelId": self.channels[t]["id"]} for k, t in subs.items()
                    ],
                }
            )
        )
        return subs

    def frames(self, timeout: float):  # type: ignore[no-untyped-def]
        """(subscription id, log time ns, payload) of each message data frame until the
        server closes (time frames are kept in ``times``)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("no frame in time")
            try:
                frame = self.ws.recv(timeout=left)
            except ConnectionClosed:
                return
            if isinstance(frame, str):
                continue
            data = self._binary(frame)
            if data is not None:
                yield data

    def close(self) -> None:
        self.ws.close()


def scene_class(channel: dict):  # type: ignore[no-untyped-def]
    """The protobuf class of an advertised foxglove.SceneUpdate channel."""
    assert channel["schemaName"] == "foxglove.SceneUpdate"
    assert channel["encoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.SceneUpdate"))


@pytest.mark.integration
@pytest.mark.parametrize(
    ("clock", "duration", "least"),
    [("sim", 200.0, 100), ("realtime", 10.0, 20)],  # 2000 and 100 ticks
)
def test_swarm_run_live_serves_the_scene(
    tmp_path: Path, clock: str, duration: float, least: int
) -> None:
    scenario = tmp_path / "six.toml"
    scenario.write_text(SIX.format(duration=duration))
    port = free_port()
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "run",
            "--scenario",
            str(scenario),
            "--live",
            str(port),
            "--out",
            str(out),
            "--no-figures",
            "--quiet",
            "--clock",
            clock,
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        client = Client(port, time.monotonic() + 120.0, alive=lambda: proc.poll() is None)
        info = client.handshake({TOPICS["scene"], TOPICS["metrics"], TOPICS["safety"]})
        assert "time" in info["capabilities"]
        assert info["name"].startswith("lmst-swarm")
        subs = client.subscribe([TOPICS["scene"], TOPICS["metrics"]])
        SceneUpdate = scene_class(client.channels[TOPICS["scene"]])
        scenes, metrics = [], []
        for sub, log_time, payload in client.frames(timeout=240.0):
            if subs[sub] == TOPICS["scene"]:
                scene = SceneUpdate.FromString(payload)
                ids = [e.id for e in scene.entities]
                assert ids == [f"robot/{i}" for i in range(6)], ids
                scenes.append(log_time)
            else:
                metrics.append(json.loads(payload))
            assert log_time % 100_000_000 == 0  # simulated time: ticks of ΔT_c = 0.1 s
        # The world ended, its server stopped and closed the connection.
        client.close()
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            with suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr[-3000:]
    # From its subscription on, the client gets (nearly) every tick's scene.
    assert len(scenes) >= least and scenes == sorted(scenes) and len(set(scenes)) == len(scenes)
    assert metrics and metrics[-1]["alive"] == 6
    assert client.times and client.times == sorted(client.times)  # the server's clock
    assert json.loads((out / "metrics.json").read_text())["complete"] is True
    assert f"live view on ws://127.0.0.1:{port}" in (out / "logs" / "world.log").read_text()


DOC = {
    "name": "live",
    "world": {"robots": 4, "area": [4.0, 4.0], "seed": 1, "duration": 1.0},
    "events": [{"type": "blackout", "t_start": 0.0, "t_end": 5.0, "region": [0, 0, 4, 4]}],
}


def test_recording_live_view_publishes_every_channel(tmp_path: Path) -> None:
    """In process: each scene topic reaches a subscribed client as it is recorded, and
    close() stops the server."""
    cfg = resolve(config_from_dict(copy.deepcopy(DOC)))
    setup = setup_from_config(cfg)
    port = free_port()
    rec = Recording(tmp_path / "recording.mcap", cfg.to_json(), setup, live_port=port)
    try:
        assert rec.live_port == port
        client = Client(port, time.monotonic() + 30.0)
        client.handshake(set(TOPICS.values()) - {TOPICS["summary"]})
        roles = ["scene", "lmst", "physical", "comm_range", "sense_range", "safety", "radio"]
        subs = client.subscribe([TOPICS[r] for r in roles] + [TOPICS["metrics"]])
        seen: dict[str, bytes] = {}
        for k in range(100):  # until the server has taken the subscriptions
            rec.on_tick(_tick(setup, k))
            while (got := _next_frame(client)) is not None:
                seen.setdefault(subs[got[0]], got[2])
            if len(seen) == len(subs):
                break
        assert set(seen) == set(subs.values())
        radio = scene_class(client.channels[TOPICS["radio"]]).FromString(seen[TOPICS["radio"]])
        assert {e.id for e in radio.entities} >= {"blackout/0"}  # the region covers them all
        assert json.loads(seen[TOPICS["metrics"]])["blacked_out"] == setup.n
    finally:
        rec.close()
    # Closing the recording stops the server: the client's connection ends (frames()
    # returns at the close and fails on a timeout) and nothing listens on the port.
    for _ in client.frames(timeout=30.0):
        pass
    assert_refused(port)


def test_a_client_that_joins_late_gets_the_configuration(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """/swarm/config is recorded once at t = 0, before any client; a client subscribing
    after 20 ticks still gets it, each of two clients does, and recording.mcap holds the
    configuration once, on one channel. foxglove-sdk's warning about the twin's topic is
    not in the log (it was in every live run's world.log)."""
    cfg = resolve(config_from_dict(copy.deepcopy(DOC)))
    setup = setup_from_config(cfg)
    port = free_port()
    rec = Recording(tmp_path / "recording.mcap", cfg.to_json(), setup, live_port=port)
    clients = []
    try:
        for k in range(20):
            rec.on_tick(_tick(setup, k))
        for _ in range(2):
            client = Client(port, time.monotonic() + 30.0)
            clients.append(client)
            client.handshake({TOPICS["config"], TOPICS["tick"]})
            advertised = [c for c in client.channels.values() if c["topic"] == TOPICS["config"]]
            assert len(advertised) == 1, advertised
            client.subscribe([TOPICS["config"]])
            got = None
            deadline = time.monotonic() + 30.0
            while got is None and time.monotonic() < deadline:
                got = _next_frame(client)
            assert got is not None, "no configuration for a late client"
            # at the live clock's time (the last tick's), not t = 0: a client already
            # there gets it again (foxglove-sdk cannot address one), and its clock must
            # not jump back
            assert got[1] == round(0.1 * 19 * 1e9), got[1]
            assert json.loads(got[2]) == {"config_json": cfg.to_json()}
    finally:
        rec.close()
        for client in clients:
            client.close()
    with open(tmp_path / "recording.mcap", "rb") as f:
        reader = make_reader(f)
        configs = [m for _, ch, m in reader.iter_messages() if ch.topic == TOPICS["config"]]
        channels = [c for c in reader.get_summary().channels.values()]
    assert [json.loads(m.data) for m in configs] == [{"config_json": cfg.to_json()}]
    assert configs[0].log_time == 0
    assert "already exists" not in caplog.text, caplog.text
    assert [c.topic for c in channels].count(TOPICS["config"]) == 1
    assert all(not c.metadata for c in channels), [c.metadata for c in channels]


def assert_refused(port: int, timeout_s: float = 10.0) -> None:
    """Nothing listens on ``port``: a connection is refused within ``timeout_s``. One
    accepted connection is not proof of a listener (loopback can connect a socket to
    itself when its ephemeral port is ``port``), so it is tried until refused."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=5).close()
        except OSError:
            return
        assert time.monotonic() < deadline, f"something still listens on port {port}"


def wait_accepted(port: int, deadline: float) -> None:
    """Until the listener on 127.0.0.1:``port`` has accepted every connection: its
    accept queue (rx_queue of its LISTEN line in /proc/net/tcp) is empty."""
    local = f"0100007F:{port:04X}"
    while True:
        queued = None
        for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[1] == local and fields[3] == "0A":  # LISTEN
                queued = int(fields[4].split(":")[1], 16)
        assert queued is not None, f"nothing listens on {local}"
        if queued == 0:
            return
        assert time.monotonic() < deadline, "the live view never accepted the connection"
        time.sleep(0.01)  # polling the kernel's queue, not a synchronisation sleep


def test_close_is_not_held_by_a_client_without_handshake(tmp_path: Path) -> None:
    """A TCP client on the live port that never sends its WebSocket handshake (a port
    scanner, a stalled viewer) holds foxglove-sdk's stop(); close() waits a bounded time,
    the file is complete and the port is closed."""
    cfg = resolve(config_from_dict(copy.deepcopy(DOC)))
    setup = setup_from_config(cfg)
    port = free_port()
    rec = Recording(tmp_path / "recording.mcap", cfg.to_json(), setup, live_port=port)
    with socket.create_connection(("127.0.0.1", port), timeout=5):
        wait_accepted(port, time.monotonic() + 30.0)
        rec.on_tick(_tick(setup, 0))
        closing = threading.Thread(target=rec.close, kwargs={"summary": {"ok": 1}})
        start = time.monotonic()
        closing.start()
        closing.join(30.0)
        assert not closing.is_alive(), "close() is held by the client"
        assert time.monotonic() - start < LIVE_STOP_TIMEOUT_S + 5.0
        assert_refused(port)
    with (tmp_path / "recording.mcap").open("rb") as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert TOPICS["summary"] in topics  # closed with its footer: the normal reader reads it


def _tick(setup, k: int) -> TickRecord:  # type: ignore[no-untyped-def]
    n = setup.n
    return TickRecord(
        k=k,
        t=0.1 * k,
        pos=np.asarray(setup.pos, dtype=float),
        vel=np.asarray(setup.vel, dtype=float),
        u=np.zeros((n, 2)),
        logical=[{(i + 1) % n} for i in range(n)],
        obs_pos=np.zeros((0, 2)),
        obs_vel=np.zeros((0, 2)),
        alive=np.ones(n, dtype=bool),
    )


def _next_frame(client: Client):  # type: ignore[no-untyped-def]
    """The next message data frame if one comes within 0.2 s, else None."""
    try:
        frame = client.ws.recv(timeout=0.2)
    except TimeoutError:
        return None
    if isinstance(frame, bytes) and frame[0] == 1:
        sub, log_time = struct.unpack_from("<IQ", frame, 1)
        return sub, log_time, frame[13:]
    return None


def test_live_flags_and_specs(tmp_path: Path) -> None:
    parser = build_parser()
    assert parser.parse_args(["run"]).live == 0  # off by default
    assert parser.parse_args(["run", "--live"]).live == LIVE_PORT == 8765
    assert parser.parse_args(["run", "--live", "9001"]).live == 9001
    args = parser.parse_args(["world", "--connect", "tcp/127.0.0.1:7447", "--live", "9002"])
    assert args.live == 9002
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "--live", "0"])
    cfg = resolve(config_from_dict(copy.deepcopy(DOC)))
    specs = role_specs(cfg, tmp_path, ["tcp/127.0.0.1:7447"], 10.0, live_port=9003)
    assert [s.live_port for s in specs] == [9003] + [0] * (len(specs) - 1)
    world = specs[0]
    assert world.cli_args()[world.cli_args().index("--live") + 1] == "9003"
    assert RoleSpec.from_dict(world.to_dict()) == world
    assert "--live" not in role_specs(cfg, tmp_path, ["tcp/127.0.0.1:7447"], 10.0)[0].cli_args()
    endpoint = ("tcp/127.0.0.1:7447",)
    with pytest.raises(ValueError, match="live_port"):
        RoleSpec("agent", "r", "c.json", endpoint, "agent-0", (0,), live_port=1)
    with pytest.raises(ValueError, match="live_port"):
        RoleSpec("world", "r", "c.json", endpoint, "world", live_port=70000)


def test_live_needs_the_world_process(capsys: pytest.CaptureFixture) -> None:
    from deploy.cli import main  # user errors are main's to report

    assert main(["run", "--backend", "inproc", "--live", "--robots", "3"]) == 2
    assert "swarm run: --live" in capsys.readouterr().err


def test_a_taken_port_is_a_clear_error(tmp_path: Path) -> None:
    cfg = resolve(config_from_dict(copy.deepcopy(DOC)))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(OSError, match=f"127.0.0.1:{port}"):
            Recording(tmp_path / "r.mcap", cfg.to_json(), setup_from_config(cfg), live_port=port)


@pytest.mark.parametrize("command", ["run", "world"])
def test_a_taken_port_stops_the_command_before_anything_starts(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """Not a traceback from the world process after the launch: a one-line error, status
    2, and no run directory."""
    from deploy.cli import cmd_world

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = tmp_path / "run"
        argv = [command, "--robots", "3", "--out", str(out), "--live", str(port), "--insecure"]
        if command == "world":
            argv += ["--connect", "tcp/127.0.0.1:7447"]
        args = build_parser().parse_args(argv)
        assert (cmd_run if command == "run" else cmd_world)(args) == 2
    err = capsys.readouterr().err
    assert f"swarm {command}: --live {port}: 127.0.0.1:{port} is taken" in err
    assert not out.exists()


def test_a_live_port_taken_after_the_check_ends_the_world_in_one_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The port is free when the command checks it and taken when the world binds it
    (another program was quicker): the world ends with status 1, one error line and its
    `end` event, not a traceback that metrics.json's incomplete_reason then quoted."""
    from dataclasses import replace

    from deploy import roles

    cfg = resolve(config_from_dict(copy.deepcopy(DOC)))
    (tmp_path / "config.json").write_text(cfg.to_json())
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        spec = RoleSpec.world(
            cfg.run_id, str(tmp_path / "config.json"), ["tcp/127.0.0.1:7447"], str(tmp_path)
        )
        with caplog.at_level("ERROR"):
            assert roles._run_world(replace(spec, live_port=port), cfg) == 1
    assert f"run aborted: live view on 127.0.0.1:{port}" in caplog.text
    end = json.loads((tmp_path / "events.jsonl").read_text().splitlines()[-1])
    assert end["kind"] == "end" and end["ok"] is False and str(port) in end["reason"]


def test_what_live_clients_make_foxglove_log_is_rate_limited() -> None:
    """A client that repeats a bad request (foxglove-sdk logs each at ERROR) gets 5 lines
    a logger and level every 10 s; the next line says how many were left out."""
    from world.recording import RateLimited

    now = [0.0]
    limit = RateLimited(burst=5, period_s=10.0, clock=lambda: now[0])

    def record(msg: str, level: int = 40) -> logging.LogRecord:
        return logging.LogRecord("foxglove.x", level, __file__, 1, msg, (), None)

    shown = [r for r in (record(f"bad {i}") for i in range(1000)) if limit.filter(r)]
    assert [r.getMessage() for r in shown] == [f"bad {i}" for i in range(5)]
    assert limit.filter(record("info", 20))  # another level: its own window
    now[0] = 10.0
    later = record("bad again")
    assert limit.filter(later)
    assert later.getMessage() == "bad again (995 more like it left out)"

"""recording.mcap and `swarm report`: nothing the world recorded is lost.

A small in-process run (obstacle, loss, a blackout at t = 0, a kill and a restart)
streams its recording; `rebuild` from the recording alone gives the same metrics and
trajectory bit for bit; recordings cut short (at byte offsets, or by SIGKILLing the
writing process mid-run) read up to their last flush and rebuild as incomplete; the
Foxglove scene channels hold, tick by tick, every entity they should (checked against
brute-force geometry and world/initial.py), also in a run with a head-on collision
(--controller consensus), a region blackout and a partition in force.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory

import deploy.inproc as inproc
from deploy.config import SwarmConfig, config_from_dict, resolve
from deploy.report import (
    RecordingError,
    add_report_parser,
    read_recording,
    rebuild,
    salvage,
)
from deploy.rundir import write_world_outputs
from world.core import WorldCore
from world.events import parse_events
from world.initial import unsafe_pairs
from world.metric_table import METRICS, NOT_RECORDED, Presence, metric
from world.recorder import EventLog
from world.recording import (
    RECORDING_NAME,
    SCENE_TOPICS,
    TOPICS,
    Recording,
    _sorted_rows,
    attach_recording,
    dashes,
    lmst_links,
    physical_pairs,
    tick_message,
)
from world.tick import TickRecord

REPO = Path(__file__).resolve().parents[1]

DOC = {
    "name": "recording",
    "world": {
        "robots": 8,
        "area": [5.0, 5.0],
        "seed": 4,
        "duration": 6.0,
        "beacon_period": 0.5,
        "control_period": 0.1,
        "v_init": [0.2, 0.6],
    },
    "channel": {"loss": "bernoulli", "p": 0.2},
    "obstacles": [{"pos": [9.0, 2.0], "vel": [-0.3, 0.0], "radius": 0.5}],
    "events": [
        {"type": "blackout", "t_start": 0.0, "t_end": 1.0, "region": [0.0, 0.0, 2.0, 2.0]},
        {"type": "kill", "t": 2.0, "robot": 3},
        {"type": "restart", "t": 4.0, "robot": 3},
    ],
}
N, M, TICKS = 8, 1, 60


def _cfg() -> SwarmConfig:
    return resolve(config_from_dict(copy.deepcopy(DOC)))


def _message(rec: TickRecord) -> dict:
    """Every field of a TickRecord, exactly (floats as their bytes)."""
    return tick_message(rec, 0.0)


@contextlib.contextmanager
def _recorded(out: Path, cfg: SwarmConfig, flush_every: int = 10) -> Iterator[dict]:
    """deploy.inproc.run_inproc with a recording attached to its WorldCore, flushed
    every ``flush_every`` ticks too (so that the file has several chunks)."""
    got: dict = {"messages": []}

    class RecordedCore(WorldCore):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            rec = attach_recording(self, out, cfg.to_json())
            got["recording"] = rec

            def sink(tick: TickRecord) -> None:
                got["messages"].append(_message(tick))
                if tick.k % flush_every == flush_every - 1:
                    rec.flush()

            self.sinks.append(sink)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(inproc, "WorldCore", RecordedCore)
        yield got


@dataclass
class Run:
    out: Path
    cfg: SwarmConfig
    metrics: dict
    messages: list[dict]  # the world's own tick records, as tick messages
    computed: set[str]  # the keys RunRecord.summary computes
    data: bytes  # recording.mcap


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    out = tmp_path_factory.mktemp("run")
    cfg = _cfg()
    events = EventLog(out / "events.jsonl")
    with _recorded(out, cfg) as got:
        t0 = time.perf_counter()
        core = inproc.run_inproc(cfg, events)
        metrics = core.summary(time.perf_counter() - t0)
    got["recording"].close(metrics)
    write_world_outputs(core, metrics, out)
    events.log(core.t, "end", ok=True)  # after the recording closed: not in it
    events.close()
    computed = set(core.record.summary({"wall_s": 0.0, "bad_messages": 0}))
    computed -= {"wall_s", "bad_messages"}
    data = (out / RECORDING_NAME).read_bytes()
    return Run(out, cfg, metrics, got["messages"], computed, data)


def _assert_prefix(ticks: list[TickRecord], messages: list[dict], timed: bool = True) -> None:
    """``ticks`` are the first of the world's tick records (``timed``: with the same
    solve times, i.e. from the same run, not only the same seed)."""
    assert len(ticks) <= len(messages)
    for rec, want in zip(ticks, messages, strict=False):
        got = _message(rec)
        if not timed:
            got["commands"]["solve_ms"] = want["commands"]["solve_ms"]
        assert got == want, rec.k


# --------------------------------------------------------------------------- (a)


def test_recording_holds_the_whole_run(run: Run) -> None:
    c = read_recording(run.out / RECORDING_NAME)
    assert not c.truncated
    assert c.config_json == run.cfg.to_json()
    assert len(c.ticks) == TICKS and c.final is not None and c.final.final
    _assert_prefix([*c.ticks, c.final], run.messages)
    assert len(run.messages) == TICKS + 1
    assert c.summary == run.metrics
    # The scenario events, t = 0 included (logged before the recording was attached,
    # replayed by EventLog.set_mirror), as in events.jsonl; not the "end" after close.
    kinds = [(e["t"], e["event"]) for e in c.events]
    assert kinds == [(0.0, "Blackout"), (2.0, "Kill"), (4.0, "Restart")]
    lines = (run.out / "events.jsonl").read_text().splitlines()
    assert len(lines) == len(c.events) + 1


def test_rebuild_equals_the_run(run: Run, tmp_path: Path) -> None:
    m = rebuild(run.out, out_dir=tmp_path, figures=False)
    assert run.computed <= set(m)
    for key in sorted(run.computed):
        assert m[key] == run.metrics[key], key  # exact, floats included
    assert m["wall_s"] == run.metrics["wall_s"]
    assert m["bad_messages"] == run.metrics["bad_messages"]
    # The launcher adds the config's area and density; a rebuild does so from the
    # recorded config (a salvaged run has them too).
    w, h = run.cfg.world.area
    assert (m["area_m2"], m["density_per_m2"]) == (w * h, len(run.cfg.robots) / (w * h))
    assert m == {
        **run.metrics,
        "complete": True,
        "area_m2": w * h,
        "density_per_m2": m["density_per_m2"],
    }
    with np.load(run.out / "trajectory.npz") as a, np.load(tmp_path / "trajectory.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for name in a.files:
            assert a[name].dtype == b[name].dtype, name
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    # An empty directory gets the run's config and events from the recording too.
    assert (tmp_path / "config.json").read_text() == run.cfg.to_json()
    assert (tmp_path / "events.jsonl").read_text().count("\n") == 3


def test_a_rebuild_in_place_keeps_the_launchers_timings(run: Run, tmp_path: Path) -> None:
    """`swarm report RUN_DIR` replaces metrics.json: what only `swarm run` measured
    (wall_total_s, real_time_factor) is kept when the old file is of the same run."""
    (tmp_path / RECORDING_NAME).write_bytes(run.data)
    timings = {"wall_total_s": 3.5, "real_time_factor": 0.25}
    old = {**run.metrics, "complete": True, **timings}
    (tmp_path / "metrics.json").write_text(json.dumps(old))
    m = rebuild(tmp_path, figures=False)
    assert {k: m[k] for k in timings} == timings
    assert json.loads((tmp_path / "metrics.json").read_text())["real_time_factor"] == 0.25
    other = {**old, "duration_s": old["duration_s"] + 1.0}  # not this recording's run
    (tmp_path / "metrics.json").write_text(json.dumps(other))
    assert not set(timings) & set(rebuild(tmp_path, figures=False))


def test_swarm_report_cli(run: Run, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    parser = argparse.ArgumentParser()
    add_report_parser(parser.add_subparsers(dest="command"))
    good = tmp_path / "good"
    good.mkdir()
    (good / RECORDING_NAME).write_bytes(run.data)
    args = parser.parse_args(["report", str(good)])
    assert args.func(args) == 0
    assert "complete" in capsys.readouterr().out
    figures = sorted(p.name for p in (good / "figures").glob("*.png"))
    assert "fig7_overview.png" in figures, figures
    for name in ("metrics.json", "trajectory.npz", "config.json", "events.jsonl"):
        assert (good / name).is_file(), name

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / RECORDING_NAME).write_bytes(b"not an mcap file at all")
    args = parser.parse_args(["report", str(bad), "--no-figures"])
    assert args.func(args) == 2  # a user error: not a recording
    assert "not a readable recording" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    args = parser.parse_args(["report", str(empty), "--no-figures"])
    assert args.func(args) == 2  # no recording at all
    args = parser.parse_args(["report", str(tmp_path / "missing")])
    assert args.func(args) == 2  # a user error: no such run directory
    assert "swarm report" in capsys.readouterr().err


def test_swarm_report_fails_when_the_figures_cannot_be_drawn(
    run: Run, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """figures/ is a file: the figures cannot be written. metrics.json and
    trajectory.npz are (they come first), and the command exits 1 with one line; it
    exited 0 with a warning in the log."""
    parser = argparse.ArgumentParser()
    add_report_parser(parser.add_subparsers(dest="command"))
    (tmp_path / RECORDING_NAME).write_bytes(run.data)
    (tmp_path / "figures").write_text("in the way")
    args = parser.parse_args(["report", str(tmp_path)])
    assert args.func(args) == 1
    err = capsys.readouterr().err
    assert "swarm report: figures not written:" in err and "Traceback" not in err, err
    assert json.loads((tmp_path / "metrics.json").read_text())["complete"] is True
    assert (tmp_path / "trajectory.npz").is_file()


def test_swarm_report_leaves_a_run_in_progress_and_a_complete_run_alone(
    run: Run, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A run still writing its directory (its lock held) is not reported on: the
    incomplete metrics.json it left made `swarm inject` think the run had ended. A
    complete run's outputs are not replaced by a damaged recording's, unless --force."""
    from deploy.runlock import claim_run_dir

    parser = argparse.ArgumentParser()
    add_report_parser(parser.add_subparsers(dest="command"))
    (tmp_path / RECORDING_NAME).write_bytes(run.data)
    args = parser.parse_args(["report", str(tmp_path), "--no-figures"])
    with claim_run_dir(tmp_path, "run"):
        assert args.func(args) == 2
    assert "holds a run in progress" in capsys.readouterr().err
    assert not (tmp_path / "metrics.json").exists()

    data = bytearray(run.data)
    data[len(data) // 2] ^= 0xFF  # inside a chunk: read up to there, no summary
    (tmp_path / RECORDING_NAME).write_bytes(bytes(data))
    whole = json.dumps({**run.metrics, "complete": True})
    (tmp_path / "metrics.json").write_text(whole)
    assert args.func(args) == 2
    assert "gives an incomplete one" in capsys.readouterr().err
    assert (tmp_path / "metrics.json").read_text() == whole
    args = parser.parse_args(["report", str(tmp_path), "--no-figures", "--force"])
    assert args.func(args) == 0
    assert json.loads((tmp_path / "metrics.json").read_text())["complete"] is False


@pytest.mark.parametrize(
    "damage",
    [
        ("events", '"hello"'),
        ("summary", '{"metrics": [1, 2]}'),
        ("summary", '{"metrics": {"complete": "no"}}'),
    ],
)
def test_swarm_report_reads_up_to_a_record_that_is_not_what_it_should_be(
    tmp_path: Path, capsys: pytest.CaptureFixture, damage: tuple[str, str]
) -> None:
    """An event that is not an object, a summary that is not a metrics.json: the report
    reads up to it, as up to any other damage (it was an AttributeError or TypeError
    traceback, and a summary whose `complete` was "no" read as complete)."""
    cfg = _cfg()
    with _recorded(tmp_path, cfg) as got:
        core = inproc.run_inproc(cfg, None)
    rec = got["recording"]
    topic, data = damage
    rec._ch[topic].log(data.encode(), log_time=10**12)  # past every tick
    rec.close(None)
    parser = argparse.ArgumentParser()
    add_report_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["report", str(tmp_path), "--no-figures"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "INCOMPLETE" in out and f"{core.k} ticks" in out, out
    assert json.loads((tmp_path / "metrics.json").read_text())["complete"] is False


# --------------------------------------------------------------------------- (b)


def test_swarm_report_says_what_it_did_not_recover(
    run: Run, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A rebuild names the keys every complete run has that it could not get back (a
    damaged metrics.json took `swarm run`'s timings with it), and prints the first line
    of a reason that ends in log lines; a whole rebuild names none."""
    parser = argparse.ArgumentParser()
    add_report_parser(parser.add_subparsers(dest="command"))
    (tmp_path / RECORDING_NAME).write_bytes(run.data)
    timings = {"wall_total_s": 3.5, "real_time_factor": 0.25}
    m_all = {**run.metrics, **timings, "complete": True}
    (tmp_path / "metrics.json").write_text(json.dumps(m_all))
    args = parser.parse_args(["report", str(tmp_path), "--no-figures"])
    assert args.func(args) == 0
    # (The fixture's world is a bare WorldCore: it has no fault keys to recover.)
    got = json.loads((tmp_path / "metrics.json").read_text())
    bare = [m.name for m in METRICS if m.presence is Presence.ALWAYS and m.name not in got]
    assert "agents_failed" in bare and "wall_total_s" not in bare
    assert capsys.readouterr().out.splitlines()[-1] == f"  not recovered: {', '.join(bare)}"
    (tmp_path / "metrics.json").write_text('{"complete": tr')
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-1].startswith("  not recovered: wall_total_s, real_time_factor, ")
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert metric("wall_total_s").text(m) == NOT_RECORDED

    cut = tmp_path / "cut"
    cut.mkdir()
    data = bytearray(run.data)
    data[len(data) // 2] ^= 0xFF  # inside a chunk: read up to there, no summary
    (cut / RECORDING_NAME).write_bytes(bytes(data))
    reason = "world died: status -9; last lines of world.log:\n12:00 world INFO: ready"
    (cut / "metrics.json").write_text(
        json.dumps({"complete": False, "incomplete_reason": reason, "duration_s": -1.0})
    )  # not this run's: its reason is not kept
    args = parser.parse_args(["report", str(cut), "--no-figures"])
    assert args.func(args) == 0
    head, missing = capsys.readouterr().out.splitlines()
    assert "INCOMPLETE: recording ends at t = " in head
    assert missing.startswith("  not recovered: ") and "bad_messages" in missing
    m = json.loads((cut / "metrics.json").read_text())
    (cut / "metrics.json").write_text(json.dumps({**m, "incomplete_reason": reason}))
    assert args.func(args) == 0
    head = capsys.readouterr().out.splitlines()[0]
    # one line, as the run's summary says it (the log's lines were cut to "world.log:)")
    assert "INCOMPLETE: world died: status -9 (see world.log); " in head, head


def test_cut_recordings_read_up_to_the_cut(run: Run, tmp_path: Path) -> None:
    size = len(run.data)
    offsets = [0, 4, 8, 30, size // 8, size // 4, size // 2, 3 * size // 4, size - 200, size - 1]
    seen = []
    for off in offsets:
        d = tmp_path / f"cut-{off}"
        d.mkdir()
        (d / RECORDING_NAME).write_bytes(run.data[:off])
        try:
            c = read_recording(d / RECORDING_NAME)
        except RecordingError:
            assert off < size // 8, off  # only a cut before the first flushed chunk
            assert salvage(d, "cut", figures=False) is None
            seen.append(0)
            continue
        assert c.truncated, off
        _assert_prefix([*c.ticks, *([c.final] if c.final else [])], run.messages)
        seen.append(len(c.ticks))
        m = salvage(d, "cut", figures=False)
        assert m is not None
        assert m["complete"] == (c.summary is not None and c.final is not None), off
        if not m["complete"]:
            assert m["incomplete_reason"] == "cut"
            assert rebuild(d, figures=False)["incomplete_reason"] == "cut"  # kept
            (d / "metrics.json").unlink()
            m = rebuild(d, figures=False)
            assert m["incomplete_reason"].startswith("recording ends at t = "), m
            assert m["duration_s"] == pytest.approx(len(c.ticks) * 0.1)
            assert m["wall_s"] == c.wall_s and m["bad_messages"] is None
        assert m["ticks"] == len(c.ticks)
    assert seen == sorted(seen), seen
    assert seen[-1] == TICKS  # cut in the summary section: every tick is there
    assert 0 < seen[5] < TICKS


def test_corrupt_chunk_stops_the_reading_there(run: Run, tmp_path: Path) -> None:
    data = bytearray(run.data)
    data[len(data) // 2] ^= 0xFF  # inside a chunk: its CRC fails
    (tmp_path / RECORDING_NAME).write_bytes(bytes(data))
    c = read_recording(tmp_path / RECORDING_NAME)
    assert c.truncated and 0 < len(c.ticks) < TICKS
    _assert_prefix(c.ticks, run.messages)
    m = salvage(tmp_path, "world died", figures=False)
    assert m is not None and m["complete"] is False


def _chunk_data_length_offsets(data: bytes) -> list[int]:
    """Where each chunk record's data_length field is (MCAP: opcode u8, length u64,
    then a chunk's start, end and uncompressed size u64, crc u32, compression string)."""
    offsets, at = [], 8  # after the magic
    while at + 9 <= len(data):
        opcode, length = data[at], int.from_bytes(data[at + 1 : at + 9], "little")
        if opcode == 0x06:  # Chunk
            name = int.from_bytes(data[at + 37 : at + 41], "little")
            offsets.append(at + 41 + name)
        if opcode == 0x0F:  # Footer
            break
        at += 9 + length
    return offsets


def test_a_huge_length_inside_a_chunk_is_damage_not_a_memory_error(
    run: Run, tmp_path: Path
) -> None:
    """A chunk whose data_length field damage set huge (its record's own length is
    fine) was read with one allocation of that size: MemoryError (OverflowError from
    2^63) out of `swarm report`. It is a chunk that does not decode: the file is read
    up to there."""
    offsets = _chunk_data_length_offsets(run.data)
    assert len(offsets) >= 3, offsets
    data = bytearray(run.data)
    for huge in (2**40, 2**63):
        data[offsets[1] : offsets[1] + 8] = huge.to_bytes(8, "little")
        (tmp_path / RECORDING_NAME).write_bytes(bytes(data))
        c = read_recording(tmp_path / RECORDING_NAME)
        assert c.truncated and 0 < len(c.ticks) < TICKS
        _assert_prefix(c.ticks, run.messages)


def test_salvage_never_raises(tmp_path: Path) -> None:
    assert salvage(tmp_path / "nowhere", "world died") is None
    assert salvage(tmp_path, "world died") is None  # no recording.mcap
    (tmp_path / RECORDING_NAME).write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    assert salvage(tmp_path, "world died") is None


CHILD = """
import sys
from pathlib import Path

import deploy.inproc as inproc
from deploy.config import config_from_json
from world.recording import attach_recording

cfg = config_from_json(Path(sys.argv[1]).read_text())
out = Path(sys.argv[2])


class RecordedCore(inproc.WorldCore):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        attach_recording(self, out, cfg.to_json())


def progress(k, total):
    print(k, flush=True)
    if k == 15:
        sys.stdin.readline()  # mid-run: wait here until killed


inproc.WorldCore = RecordedCore
inproc.run_inproc(cfg, None, progress)
print("finished", flush=True)
"""


def _read_line(proc: subprocess.Popen, sel: selectors.BaseSelector, deadline: float) -> str:
    while True:
        left = deadline - time.monotonic()
        if left <= 0 or not sel.select(timeout=left):
            raise AssertionError("the recording child reported no progress in time")
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f"the recording child exited early: {proc.wait(10)}")
        return line.strip()


def test_sigkilled_writer_leaves_a_readable_recording(run: Run, tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(run.cfg.to_json())
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path / "config.json"), str(tmp_path)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + 120.0
        while _read_line(proc, sel, deadline) != "15":
            pass
        # The child waits after its 15th step: the flusher writes those steps within
        # its period (0.5 s) although nothing else is logged.
        path = tmp_path / RECORDING_NAME
        flushed = deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            with contextlib.suppress(RecordingError):
                if len(read_recording(path).ticks) == 15:
                    flushed = time.monotonic()
                    break
            time.sleep(0.05)  # polling a condition, with a deadline
        assert flushed < deadline, "the background flush never wrote ticks 0-14"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        proc.stdin.close()
        proc.stdout.close()
    c = read_recording(tmp_path / RECORDING_NAME)
    assert c.truncated and c.final is None and c.summary is None
    assert len(c.ticks) == 15
    _assert_prefix(c.ticks, run.messages, timed=False)  # the same run, up to the kill
    # The recipe of world/recording.py for the mcap package: every channel's messages
    # of the 15 steps, in log-time order, up to the open chunk's error.
    path = tmp_path / RECORDING_NAME
    times: dict[str, list[int]] = {}
    with open(path, "rb") as f, pytest.raises(McapError):
        reader = NonSeekingReader(f, record_size_limit=path.stat().st_size)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.log_time)
    everything = [t for ts in times.values() for t in ts]
    assert set(times) >= {TOPICS["tick"], TOPICS["metrics"], "/swarm/scene", "/swarm/robots"}
    assert times[TOPICS["tick"]] == [round(k * 0.1 * 1e9) for k in range(15)]
    assert all(ts == sorted(ts) for ts in times.values()) and max(everything) == 14 * 10**8
    m = rebuild(tmp_path, figures=False)
    assert m["complete"] is False
    assert m["incomplete_reason"] == "recording ends at t = 1.5 s without the world's summary"
    assert m["duration_s"] == pytest.approx(1.5)
    assert m["ticks"] == 15


# --------------------------------------------------------------------------- (c)


def _scenes(path: Path) -> tuple[dict[str, list], dict[str, str], list[dict], list]:
    """Every decoded message of the scene topics by topic (log_time, SceneUpdate), the
    schema of each scene and log topic, the /swarm/metrics messages, the log lines."""
    topics = [TOPICS[r] for r in SCENE_TOPICS]
    scenes: dict[str, list] = {t: [] for t in topics}
    schemas: dict[str, str] = {}
    logs = []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=[*topics, TOPICS["log"]]
        ):
            schemas[channel.topic] = schema.name
            if channel.topic == TOPICS["log"]:
                logs.append((message, decoded))
            else:
                scenes[channel.topic].append((message.log_time, decoded))
        fh.seek(0)
        metrics = [
            json.loads(m.data) for _, _, m in make_reader(fh).iter_messages([TOPICS["metrics"]])
        ]
    return scenes, schemas, metrics, logs


def _clouds(path: Path) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """/swarm/robots: (log time, xyz (N, 3), rgba (N, 4)) of every message."""
    out = []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, _, message, cloud in reader.iter_decoded_messages([TOPICS["robots"]]):
            assert schema.name == "foxglove.PointCloud"
            assert [f.name for f in cloud.fields] == [
                "x",
                "y",
                "z",
                "red",
                "green",
                "blue",
                "alpha",
            ]
            raw = np.frombuffer(cloud.data, dtype=np.uint8).reshape(-1, cloud.point_stride)
            xyz = raw[:, :12].copy().view("<f4").reshape(-1, 3)
            out.append((message.log_time, xyz.astype(float), raw[:, 12:16]))
    return out


def _brute_pairs(pos: np.ndarray, keep) -> list[tuple[int, int]]:  # type: ignore[no-untyped-def]
    n = pos.shape[0]
    return [
        (a, b)
        for a in range(n)
        for b in range(a + 1, n)
        if keep(a, b, float(np.hypot(*(pos[b] - pos[a]))))
    ]


def _expected_ids(rec: TickRecord, cfg: SwarmConfig) -> dict[str, set[str]]:
    """The entity ids each scene topic must hold at ``rec``, from brute force and
    world/initial.py alone (not from world/recording.py)."""
    s = np.array([r.radius for r in cfg.robots])
    orad = np.array([o.radius for o in cfg.obstacles]).reshape(-1)
    n, m = len(s), orad.size
    touching = _brute_pairs(rec.pos, lambda a, b, d: d < s[a] + s[b])
    otouching = [
        (i, o)
        for i in range(n)
        for o in range(m)
        if np.hypot(*(rec.obs_pos[o] - rec.pos[i])) < s[i] + orad[o]
    ]
    bad = unsafe_pairs(
        rec.pos,
        rec.vel,
        s,
        np.array([r.a_max for r in cfg.robots]),
        rec.obs_pos,
        rec.obs_vel,
        orad,
        v_max=np.array([r.v_max for r in cfg.robots]),
    )
    robots_out = {(i, j) for kind, i, j in bad if kind == "robot"}
    obstacles_out = {(i, j) for kind, i, j in bad if kind == "obstacle"}
    assert set(touching) <= robots_out and set(otouching) <= obstacles_out  # contact is outside
    safety = {f"contact/{a}-{b}" for a, b in touching}
    safety |= {f"contact/{i}-obstacle/{o}" for i, o in otouching}
    safety |= {f"unsafe/{a}-{b}" for a, b in robots_out - set(touching)}
    safety |= {f"unsafe/{i}-obstacle/{o}" for i, o in obstacles_out - set(otouching)}
    schedule = parse_events(list(cfg.events))
    blackouts = [e for e in schedule.events if e.type == "blackout"]
    active = [(k, b) for k, b in enumerate(blackouts) if b.active(rec.t)]
    radio = {f"blackout/{k}" for k, b in active if b.region is not None}
    if active:
        silenced = schedule.blocked(rec.t, rec.pos) & rec.alive
        radio |= {f"blacked_out/{i}" for i in np.flatnonzero(silenced)}
    partitions = [e for e in schedule.events if e.type == "partition"]
    for p, part in enumerate(partitions):
        if part.active(rec.t):
            labels = part.labels(n)
            radio |= {f"partition/{p}/{'rest' if g < 0 else g}" for g in set(labels.tolist())}
    return {
        "scene": {*(f"robot/{i}" for i in range(n)), *(f"obstacle/{j}" for j in range(m))},
        "lmst": {"lmst/two_way", "lmst/one_way"},
        "physical": {"physical"},
        "comm_range": {"range/comm"},
        "sense_range": {"range/sense"},
        "safety": safety,
        "radio": radio,
    }


def _check_tick(rec: TickRecord, cfg: SwarmConfig, scenes: dict[str, object]) -> dict[str, int]:
    """Every scene topic at ``rec`` against brute force; the entity count of each kind."""
    n = len(cfg.robots)
    s = np.array([r.radius for r in cfg.robots])
    comm = np.array([r.comm_range for r in cfg.robots])
    sense = np.array([r.sense_range for r in cfg.robots])
    want = _expected_ids(rec, cfg)
    ents = {role: {e.id: e for e in scenes[role].entities} for role in SCENE_TOPICS}
    for role in SCENE_TOPICS:
        assert set(ents[role]) == want[role], (rec.k, role)
        assert len(scenes[role].entities) == len(want[role]), (rec.k, role)  # no duplicates
    for role in ("safety", "radio"):  # their entities come and go: each update starts afresh
        assert [d.type for d in scenes[role].deletions] == [1], role  # ALL
    robots = [ents["scene"][f"robot/{i}"] for i in range(n)]
    for i, e in enumerate(robots):
        body, arrow = e.cylinders[0], e.arrows[0]
        assert (body.pose.position.x, body.pose.position.y) == tuple(rec.pos[i])
        assert body.size.x == pytest.approx(2 * s[i])
        assert arrow.shaft_length == pytest.approx(np.hypot(*rec.vel[i]))
        assert (body.color.r == body.color.g == body.color.b) == (not rec.alive[i])  # grey
        assert e.timestamp.seconds * 10**9 + e.timestamp.nanos == round(rec.t * 1e9)
    for j, e in enumerate(ents["scene"][f"obstacle/{j}"] for j in range(len(cfg.obstacles))):
        assert e.cylinders[0].pose.position.x == rec.obs_pos[j, 0]
    # LMST: two-way solid over the robots' points, one-way dashed (explicit points).
    two = sorted(
        {(min(i, j), max(i, j)) for i in range(n) for j in rec.logical[i] if i in rec.logical[j]}
    )
    one = sorted((i, j) for i in range(n) for j in rec.logical[i] if i not in rec.logical[j])
    solid = ents["lmst"]["lmst/two_way"].lines[0]
    assert [(p.x, p.y) for p in solid.points] == [tuple(p) for p in rec.pos.tolist()]
    assert list(solid.indices) == [v for pair in two for v in pair]
    dashed = ents["lmst"]["lmst/one_way"].lines[0]
    length = [np.hypot(*(rec.pos[j] - rec.pos[i])) for i, j in one]
    assert len(dashed.points) == 2 * sum(max(int(np.ceil(d / 0.5)), 1) for d in length)
    assert not dashed.indices and solid.type == dashed.type == 2  # LINE_LIST
    phys = _brute_pairs(
        rec.pos, lambda a, b, d: rec.alive[a] and rec.alive[b] and d <= min(comm[a], comm[b])
    )
    assert list(ents["physical"]["physical"].lines[0].indices) == [v for pr in phys for v in pr]
    live = np.flatnonzero(rec.alive)
    for role, radius in (("comm_range", comm), ("sense_range", sense)):
        discs = next(iter(ents[role].values())).cylinders
        assert [(c.pose.position.x, c.pose.position.y) for c in discs] == [
            tuple(rec.pos[i]) for i in live
        ]
        assert [c.size.x for c in discs] == pytest.approx(2 * radius[live])
    counts = {role: len(ents[role]) for role in SCENE_TOPICS}
    counts.update(
        contacts=sum(k.startswith("contact/") for k in ents["safety"]),
        unsafe=sum(k.startswith("unsafe/") for k in ents["safety"]),
        blackouts=sum(k.startswith("blackout/") for k in ents["radio"]),
        blacked_out=sum(k.startswith("blacked_out/") for k in ents["radio"]),
        partition_groups=sum(k.startswith("partition/") for k in ents["radio"]),
        one_way=len(one),
        two_way=len(two),
        comm_discs=len(next(iter(ents["comm_range"].values())).cylinders),
    )
    return counts


def _check_recording(out: Path, cfg: SwarmConfig, metrics: dict) -> list[dict[str, int]]:
    """Every tick of out/recording.mcap checked; the per-tick entity counts."""
    c = read_recording(out / RECORDING_NAME)
    ticks = [*c.ticks, c.final]
    scenes, schemas, per_tick, _ = _scenes(out / RECORDING_NAME)
    assert {schemas[TOPICS[r]] for r in SCENE_TOPICS} == {"foxglove.SceneUpdate"}
    counts = []
    for k, rec in enumerate(ticks):
        at = {}
        for role in SCENE_TOPICS:
            log_time, scene = scenes[TOPICS[role]][k]
            assert log_time == round(rec.t * 1e9), role
            at[role] = scene
        tick_counts = _check_tick(rec, cfg, at)
        m = per_tick[k]
        assert (m["k"], m["t"], m["final"]) == (rec.k, rec.t, rec.final)
        assert m["contacts"] == tick_counts["contacts"]
        assert m["unsafe_pairs"] == tick_counts["contacts"] + tick_counts["unsafe"]
        assert m["blacked_out"] == tick_counts["blacked_out"]
        assert m["alive"] == tick_counts["comm_discs"] == int(rec.alive.sum())
        assert m["lmst_one_way"] <= tick_counts["one_way"]
        v = rec.vel[rec.alive]
        assert m["velocity_spread"] == pytest.approx(float(np.max(np.hypot(*(v - v.mean(0)).T))))
        counts.append(tick_counts)
    assert len(scenes[TOPICS["scene"]]) == len(ticks) == len(per_tick)
    clouds = _clouds(out / RECORDING_NAME)
    assert len(clouds) == len(ticks)
    for (log_time, xyz, rgba), rec in zip(clouds, ticks, strict=True):
        assert log_time == round(rec.t * 1e9)
        np.testing.assert_allclose(xyz[:, :2], rec.pos, rtol=1e-6, atol=1e-5)  # float32
        assert ((rgba[:, 0] == rgba[:, 1]) & (rgba[:, 1] == rgba[:, 2]) == ~rec.alive).all()
    # The running values end where metrics.json does.
    assert per_tick[-1]["collisions"] == metrics["collisions"]
    assert per_tick[-1]["min_separation"] == pytest.approx(metrics["min_separation_m"], rel=1e-12)
    assert sum(m["lmst_connected"] for m in per_tick) > 0
    return counts


def test_scene_entities_tick_by_tick(run: Run) -> None:
    counts = _check_recording(run.out, run.cfg, run.metrics)
    assert [c["scene"] for c in counts] == [N + M] * (TICKS + 1)
    assert all(c["lmst"] == 2 and c["physical"] == 1 for c in counts)
    # The region blackout [0, 1) s is drawn while in force, with the robots it silences.
    assert [c["blackouts"] for c in counts] == [1] * 10 + [0] * (TICKS + 1 - 10)
    assert any(c["blacked_out"] for c in counts[:10]) and not any(
        c["blacked_out"] for c in counts[10:]
    )
    # Robot 3 is dead in [2, 4) s: no range discs of its own.
    assert [c["comm_discs"] for c in counts[20:40]] == [N - 1] * 20
    assert counts[45]["comm_discs"] == N
    assert any(c["two_way"] for c in counts)


def test_people_channels(run: Run) -> None:
    _, schemas, per_tick, logs = _scenes(run.out / RECORDING_NAME)
    assert schemas[TOPICS["log"]] == "foxglove.Log"
    assert [d.name for _, d in logs] == ["event"] * 3
    assert [m.log_time for m, _ in logs] == [0, 2_000_000_000, 4_000_000_000]
    with open(run.out / RECORDING_NAME, "rb") as fh:
        counters = [
            json.loads(m.data) for _, _, m in make_reader(fh).iter_messages([TOPICS["counters"]])
        ]
    assert len(counters) == TICKS
    assert sum(c["beacons_sent"] for c in counters) == run.metrics["beacons_sent"]
    rates = [c["observed_loss_rate"] for c in counters if c["beacons_in_range"]]
    assert rates and all(0.0 <= r <= 1.0 for r in rates)
    assert len(per_tick) == TICKS + 1 and per_tick[-1]["final"]
    keys = set(per_tick[0])
    for key in (
        "velocity_spread",
        "min_gap",
        "collisions",
        "physical_connected",
        "lmst_connected",
        "mean_physical_degree",
        "mean_logical_degree",
    ):
        assert key in keys, key


#: Two robots head-on at 3 m/s closing under eq. 17 without the safety term (they
#: collide), two more under a region blackout; a partition splits the four.
CRASH = {
    "name": "crash",
    "world": {"duration": 4.0, "beacon_period": 0.5, "control_period": 0.1},
    "agent": {"controller": "consensus"},
    "robots": [
        {"pos": [0.0, 0.0], "vel": [1.5, 0.0]},
        {"pos": [5.0, 0.0], "vel": [-1.5, 0.0]},
        {"pos": [0.0, 6.0], "vel": [0.5, 0.0]},
        {"pos": [4.0, 6.0], "vel": [0.5, 0.0]},
    ],
    "events": [
        {"type": "blackout", "t_start": 0.5, "t_end": 3.0, "region": [-1.0, 5.0, 4.5, 7.0]},
        {"type": "partition", "t_start": 1.0, "t_end": 2.5, "groups": [[0, 2], [1]]},
    ],
}


def test_scene_entities_with_a_collision_a_blackout_and_a_partition(tmp_path: Path) -> None:
    cfg = resolve(config_from_dict(copy.deepcopy(CRASH)))
    with _recorded(tmp_path, cfg) as got:
        core = inproc.run_inproc(cfg)
        metrics = core.summary(0.0)
    got["recording"].close(metrics)
    assert metrics["collisions"] >= 1
    counts = _check_recording(tmp_path, cfg, metrics)
    assert any(c["contacts"] for c in counts)
    assert any(c["unsafe"] for c in counts)  # before they touch, the pair is outside X^S
    t = [k * 0.1 for k in range(len(counts))]
    assert [c["blackouts"] for c in counts] == [int(0.5 <= x < 3.0) for x in t]
    assert any(c["blacked_out"] for c in counts)
    # The partition: groups 0, 1 and the unlisted robot 3 ("rest") while in force.
    assert [c["partition_groups"] for c in counts] == [3 * (1.0 <= x < 2.5) for x in t]


def test_link_helpers() -> None:
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 5.0], [9.0, 9.0]])
    comm = np.array([4.0, 8.0, 6.0, 20.0])
    alive = np.array([True, True, True, False])
    # 0-1: 3 <= 4; 0-2: 5 > 4; 1-2: 5.83 <= 6; robot 3 is dead.
    assert physical_pairs(pos, comm, alive).tolist() == [[0, 1], [1, 2]]
    two, one = lmst_links([{1}, {0, 2}, set(), {3, 0}], 4)  # 3 -> 3 is ignored
    assert two.tolist() == [[0, 1]] and one.tolist() == [[1, 2], [3, 0]]
    ends = dashes(np.array([[0.0, 0.0]]), np.array([[1.2, 0.0]]), 0.3, 0.2)
    assert ends[:, 0].tolist() == pytest.approx([0.0, 0.3, 0.5, 0.8, 1.0, 1.2])
    short = dashes(np.array([[0.0, 0.0]]), np.array([[0.0, 0.1]]), 0.3, 0.2)
    assert short.tolist() == [[0.0, 0.0], [0.0, 0.1]]


@pytest.mark.parametrize("rows", [0, 1, 40, 3000])
def test_sorted_rows_is_lexicographic(rows: int) -> None:
    """Both ways of sorting pair rows (lexsort, integer keys) give np.lexsort's order."""
    rng = np.random.default_rng(rows)
    pairs = rng.integers(0, 50, size=(rows, 2)).astype(np.int64)  # with repeated rows
    got = _sorted_rows(pairs)
    assert got.dtype == np.int64 and got.shape == (rows, 2)
    assert got.tolist() == sorted(pairs.tolist())


def test_scene_encoding_matches_the_foxglove_schema() -> None:
    """The hand-encoded layers use the field numbers of foxglove's descriptor."""
    from foxglove.messages import SceneUpdate
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(SceneUpdate.get_schema().data)
    fields = {
        (m.name, f.name): f.number for fd in fds.file for m in fd.message_type for f in m.field
    }
    want = {
        ("SceneUpdate", "entities"): 2,
        ("SceneEntity", "timestamp"): 1,
        ("SceneEntity", "frame_id"): 2,
        ("SceneEntity", "id"): 3,
        ("SceneEntity", "arrows"): 7,
        ("SceneEntity", "cylinders"): 10,
        ("SceneEntity", "lines"): 11,
        ("CylinderPrimitive", "pose"): 1,
        ("CylinderPrimitive", "size"): 2,
        ("CylinderPrimitive", "bottom_scale"): 3,
        ("CylinderPrimitive", "top_scale"): 4,
        ("CylinderPrimitive", "color"): 5,
        ("ArrowPrimitive", "shaft_length"): 2,
        ("ArrowPrimitive", "shaft_diameter"): 3,
        ("ArrowPrimitive", "head_length"): 4,
        ("ArrowPrimitive", "head_diameter"): 5,
        ("ArrowPrimitive", "color"): 6,
        ("LinePrimitive", "type"): 1,
        ("LinePrimitive", "pose"): 2,
        ("LinePrimitive", "thickness"): 3,
        ("LinePrimitive", "points"): 5,
        ("LinePrimitive", "color"): 6,
        ("LinePrimitive", "indices"): 8,
        ("Pose", "position"): 1,
        ("Pose", "orientation"): 2,
        ("Quaternion", "z"): 3,
        ("Quaternion", "w"): 4,
        ("Color", "a"): 4,
    }
    assert {k: fields[k] for k in want} == want


# --------------------------------------------------------------------------- pieces


def test_a_flush_that_fails_is_one_line_not_a_thread_traceback(
    run: Run, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The flusher thread's write fails (a full disk): one error line, and the thread
    ends; it died with "Exception in thread recording-flush" and a traceback."""
    import threading

    from world.core import setup_from_config

    c = read_recording(run.out / RECORDING_NAME)
    rec = Recording(
        tmp_path / RECORDING_NAME,
        run.cfg.to_json(),
        setup_from_config(run.cfg),
        flush_period_s=0.01,
    )
    hooked: list[object] = []
    before = threading.excepthook
    threading.excepthook = hooked.append
    try:
        rec.on_tick(c.ticks[0])

        def full(*_args: object) -> None:
            raise OSError(28, "No space left on device")

        rec._flush_locked = full  # type: ignore[method-assign]
        with caplog.at_level("ERROR", logger="swarm.recording"):
            rec.on_tick(c.ticks[1])  # dirty: the flusher's next round fails
            rec._flusher.join(timeout=10.0)
        assert not rec._flusher.is_alive()
        assert "flush failed, the recording stops here" in caplog.text
        assert "No space left on device" in caplog.text
        assert hooked == []
    finally:
        threading.excepthook = before
        del rec._flush_locked
        rec.close(None)


def test_first_tick_is_flushed_at_once(run: Run, tmp_path: Path) -> None:
    c = read_recording(run.out / RECORDING_NAME)
    from world.core import setup_from_config

    path = tmp_path / RECORDING_NAME
    rec = Recording(path, run.cfg.to_json(), setup_from_config(run.cfg), flush_period_s=3600)
    try:
        rec.on_tick(c.ticks[0])
        assert len(read_recording(path).ticks) == 1  # flushed by the first tick
        rec.on_tick(c.ticks[1])
        rec.on_event(0.1, "note", {"x": 1})
        assert len(read_recording(path).ticks) == 1  # not yet: the period is an hour
        rec.flush()
        got = read_recording(path)
        assert len(got.ticks) == 2 and got.events == [{"t": 0.1, "kind": "note", "x": 1}]
        assert got.truncated
    finally:
        rec.close(None)
    rec.close({"ignored": True})  # idempotent
    rec.on_event(0.2, "late", {})  # dropped after close
    with pytest.raises(ValueError, match="closed"):
        rec.on_tick(c.ticks[2])
    got = read_recording(path)
    assert not got.truncated and got.summary is None and len(got.events) == 1
    m = rebuild(tmp_path, figures=False)
    assert m["complete"] is False and m["ticks"] == 2


def test_event_log_mirror_and_replay(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_text('{"t": 0.0, "kind": "old run"}\n')
    seen: list[tuple] = []
    log = EventLog(path)
    log.log(0.0, "event", event="Blackout", robots={2, 1})
    log.set_mirror(lambda t, kind, fields: seen.append((t, kind, fields)))
    log.log(1.5, "deadline_miss", robots=[3])
    log.close()
    assert seen == [
        (0.0, "event", {"event": "Blackout", "robots": [1, 2]}),
        (1.5, "deadline_miss", {"robots": [3]}),
    ]
    mirrored: list[tuple] = []
    with EventLog(path, mirror=lambda *a: mirrored.append(a)) as again:
        again.log(2.0, "end", ok=True)
    assert mirrored == [(2.0, "end", {"ok": True})]
    assert len(path.read_text().splitlines()) == 4


def test_a_whole_recording_keeps_the_worlds_own_verdict(run: Run, tmp_path: Path) -> None:
    from world.core import setup_from_config

    c = read_recording(run.out / RECORDING_NAME)
    with Recording(tmp_path / RECORDING_NAME, c.config_json, setup_from_config(run.cfg)) as rec:
        for tick in [*c.ticks, c.final]:
            rec.on_tick(tick)
        rec.on_event(1.0, "agent_failed", {"robot": np.int64(3), "ids": {2, 1}})
        verdict = {"complete": False, "incomplete_reason": "agent 3 failed"}
        rec.close({**run.metrics, **verdict})
    m = rebuild(tmp_path, figures=False)
    assert m["complete"] is False and m["incomplete_reason"] == "agent 3 failed"
    assert read_recording(tmp_path / RECORDING_NAME).events == [
        {"t": 1.0, "kind": "agent_failed", "robot": 3, "ids": [1, 2]}
    ]
    for key in run.computed:
        assert m[key] == run.metrics[key], key


def test_the_shipped_foxglove_layout() -> None:
    """deploy/foxglove/lmst-swarm.json is what make_layout.py makes, and it names only
    topics and fields the recording has."""
    import importlib.util

    from world import recording

    path = REPO / "deploy" / "foxglove" / "make_layout.py"
    spec = importlib.util.spec_from_file_location("make_layout", path)
    assert spec is not None and spec.loader is not None
    make_layout = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_layout)
    shipped = (REPO / "deploy" / "foxglove" / "lmst-swarm.json").read_text()
    assert shipped == make_layout.layout_json()
    doc = json.loads(shipped)
    panels = doc["configById"]
    assert set(panels["3D!swarm"]["topics"]) == {TOPICS[r] for r in (*SCENE_TOPICS, "robots")}
    assert panels["3D!swarm"]["topics"][TOPICS["robots"]]["visible"] is False
    fields = {
        TOPICS["metrics"]: set(recording._METRICS_SCHEMA["properties"]),
        TOPICS["counters"]: set(recording._COUNTERS_SCHEMA["properties"]),
    }
    paths = [p["value"] for c in panels.values() for p in c.get("paths", [])]
    assert len(paths) > 10
    for value in paths:
        topic, field = value.split(".", 1)
        assert field in fields[topic], value
    assert panels["RosOut!events"]["topicToRender"] == TOPICS["log"]

    def ids(node: object) -> set[str]:
        if isinstance(node, str):
            return {node}
        assert isinstance(node, dict)
        return ids(node["first"]) | ids(node["second"])

    tabs = {i for tab in panels["Tab!metrics"]["tabs"] for i in ids(tab["layout"])}
    assert ids(doc["layout"]) | tabs == set(panels)  # every panel placed, none missing

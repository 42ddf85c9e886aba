"""Bad scenario and config input is a ConfigError naming the field, never a crash.

Each case here was found by fuzzing the loaders: before the fix it raised an
IndexError, TypeError, OverflowError, MemoryError... from deep inside the run, or was
accepted silently. Unit level: load_scenario / config_from_dict / resolve /
with_overrides / config_from_json are called directly.
"""

from __future__ import annotations

import json
import logging
import re
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest

from deploy.config import (
    MAX_ROBOT_TICKS,
    MAX_TICKS,
    ConfigError,
    SwarmConfig,
    auto_packing,
    config_from_dict,
    config_from_json,
    load_scenario,
    resolve,
    with_overrides,
)
from world.channel import MAX_DELAY_S, ChannelConfig
from world.inject import injection_to_event

SMALL = """
[world]
robots = 4
area = [10.0, 10.0]
duration = 1.0
"""


def _doc(text: str) -> dict:
    return tomllib.loads(text)


def _cfg(text: str, name: str = "fuzz") -> SwarmConfig:
    return config_from_dict(_doc(text), name=name)


def _resolved(text: str) -> SwarmConfig:
    return resolve(_cfg(text))


# --------------------------------------------------------------- 1. event robot ids

_BAD_EVENTS = [
    ('type = "kill"\nt = 0.5\nrobot = 99', "kill", 99),
    ('type = "restart"\nt = 0.5\nrobot = 7', "restart", 7),
    ('type = "blackout"\nt_start = 0.5\nt_end = 0.8\nrobots = [50, 60]', "blackout", 50),
    ('type = "partition"\nt_start = 0\nt_end = 1\ngroups = [[0, 1], [100, 200]]', "partition", 100),
]


@pytest.mark.parametrize(("table", "kind", "robot"), _BAD_EVENTS)
def test_an_event_naming_a_missing_robot_is_refused_when_the_scenario_loads(
    table: str, kind: str, robot: int
) -> None:
    text = SMALL + '[[events]]\ntype = "kill"\nt = 0.2\nrobot = 0\n'
    text += f"[[events]]\n{table}\n"
    if kind == "restart":
        text = SMALL + f"[[events]]\n{table}\n"
    index = 0 if kind == "restart" else 1
    msg = f"[[events]][{index}] ({kind}): names robot {robot}, but the run has 4 robots (0-3)"
    with pytest.raises(ConfigError, match=re.escape(msg)):
        _resolved(text)


def test_a_swarm_made_smaller_keeps_the_events_of_its_robots(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """--robots below what a scenario's events name: those robots leave the events (and
    an event left with nothing to act on goes), with a warning; the run is valid."""
    text = SMALL.replace("robots = 4", "robots = 12") + "".join(
        f"[[events]]\n{table}\n"
        for table in (
            'type = "kill"\nt = 0.2\nrobot = 10',
            'type = "restart"\nt = 0.4\nrobot = 10',
            'type = "kill"\nt = 0.3\nrobot = 1',
            'type = "blackout"\nt_start = 0.1\nt_end = 0.5\nrobots = [2, 11]',
            'type = "blackout"\nt_start = 0.1\nt_end = 0.5\nrobots = [9, 11]',
            'type = "partition"\nt_start = 0\nt_end = 1\ngroups = [[0, 1], [2, 3, 8]]',
            'type = "partition"\nt_start = 0\nt_end = 1\ngroups = [[0, 1, 2, 3], [6, 7]]',
            'type = "partition"\nt_start = 0\nt_end = 1\ngroups = [[0, 1], [6, 7]]',
        )
    )
    cfg = config_from_dict(tomllib.loads(text))
    assert cfg.world.robots == 12
    with caplog.at_level(logging.WARNING):
        small = resolve(with_overrides(cfg, robots=4))
    assert [dict(e) for e in small.events] == [
        {"type": "kill", "t": 0.3, "robot": 1},
        {"type": "blackout", "t_start": 0.1, "t_end": 0.5, "robots": [2]},
        {"type": "partition", "t_start": 0, "t_end": 1, "groups": [[0, 1], [2, 3]]},
        {"type": "partition", "t_start": 0, "t_end": 1, "groups": [[0, 1]]},  # 2, 3 apart
    ]
    assert "[[events]][0] (kill) of robot 10: left out" in caplog.text
    assert "[[events]][6] (partition): cuts nothing among 4 robots" in caplog.text
    # The shipped lossy scenario at a third of its size runs its events on what is left.
    lossy = resolve(with_overrides(load_scenario("lossy"), robots=10))
    assert [e["type"] for e in lossy.events] == ["blackout", "channel_change"]
    assert with_overrides(load_scenario("lossy"), robots=30).events == load_scenario("lossy").events


def test_an_event_after_the_end_of_the_run_is_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    text = SMALL + '[[events]]\ntype = "kill"\nt = 500.0\nrobot = 1\n'
    with caplog.at_level(logging.WARNING):
        cfg = _resolved(text)
    assert cfg.events
    assert "[[events]][0] (kill) at t = 500 s is after the end of the run" in caplog.text


def test_an_event_at_the_end_and_a_short_ttl_are_warnings(
    caplog: pytest.LogCaptureFixture,
) -> None:
    text = SMALL + '[agent]\nttl_periods = 0.5\n[[events]]\ntype = "kill"\nt = 1.0\nrobot = 1\n'
    with caplog.at_level(logging.WARNING):
        cfg = _resolved(text)
    assert cfg.events and cfg.agent.ttl_periods == 0.5
    assert "[[events]][0] (kill) at t = 1 s is at the end of the run" in caplog.text
    assert "agent.ttl_periods = 0.5: a neighbour's entry expires after 0.05 s" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        _resolved(SMALL)
    assert caplog.text == ""


def test_loss_replaced_by_a_scenario_change_is_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    """lossy switches to 1 % Bernoulli at 30 s: --loss 0.3 holds only until then."""
    with caplog.at_level(logging.WARNING):
        with_overrides(load_scenario("lossy"), loss=0.3)
    assert "--loss 0.3 holds until t = 30.0 s, where scenario lossy's channel_change" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        with_overrides(load_scenario("lossy"), delay=0.2)  # carried over: nothing to say
        with_overrides(load_scenario("paper"), loss=0.3)
    assert "holds until" not in caplog.text


def test_a_scenario_channel_change_keeps_the_delay_given_on_the_command_line() -> None:
    """lossy's change to 1 % Bernoulli loss names only the loss model: the delay and the
    jitter in force (the scenario's, or --delay / --jitter, or a study's sweep) go on."""
    from world.core import setup_from_config
    from world.events import ChannelChange

    def change(cfg: object) -> dict[str, object]:
        (event,) = [e for e in setup_from_config(cfg).events.events if isinstance(e, ChannelChange)]
        return event.channel

    lossy = resolve(load_scenario("lossy"))
    assert change(lossy) == {"loss": "bernoulli", "p": 0.01, "delay_s": 0.05, "jitter_s": 0.05}
    slow = resolve(with_overrides(load_scenario("lossy"), delay=0.2, jitter=0.0))
    assert change(slow) == {"loss": "bernoulli", "p": 0.01, "delay_s": 0.2, "jitter_s": 0.0}
    # config.json keeps the scenario's table, the patch; a run from it resolves the same.
    assert slow.events[-1]["channel"] == {"loss": "bernoulli", "p": 0.01}
    assert change(config_from_json(slow.to_json())) == change(slow)


def test_a_bad_channel_is_named_before_the_events_that_patch_it() -> None:
    """An invalid [channel] with a change that patches it: the error names [channel],
    with the scenario's robot count or a smaller --robots (which checks the events
    early), not the change, whose patch over a channel that is not there is moot."""
    text = (
        "[world]\nrobots = 8\narea = [10.0, 10.0]\nduration = 2.0\n"
        '[channel]\nloss = "bernoulli"\np = 7.0\n'
        '[[events]]\ntype = "channel_change"\nt = 1.0\nchannel = {p = 0.02}\n'
    )
    with pytest.raises(ConfigError, match=r"^\[channel\]: .*p"):
        _resolved(text)
    with pytest.raises(ConfigError, match=r"^\[channel\]: .*p"):
        resolve(with_overrides(_cfg(text), robots=4))


def test_a_duration_that_is_not_whole_control_periods_is_refused() -> None:
    """A run lasts exactly its duration: 3.5 s at ΔT_c = 1 s used to run 4 s (and an
    event at 3.8 s, warned as never happening, happened at the final sample)."""
    periods = "duration = 3.5\ncontrol_period = 1.0\nbeacon_period = 1.0"
    text = SMALL.replace("duration = 1.0", periods)
    with pytest.raises(ConfigError, match=r"world\.duration: 3\.5 s .*give 3 s or 4 s"):
        _resolved(text)
    with pytest.raises(ConfigError, match=r"world\.duration: 1\.05 s .*give 1 s or 1\.1 s"):
        resolve(with_overrides(_cfg(SMALL), duration=1.05))
    # 60 s at 0.1 s is 599.999... in floating point: whole.
    assert resolve(with_overrides(_cfg(SMALL), duration=60.0)).world.ticks == 600
    assert resolve(with_overrides(_cfg(SMALL), duration=0.3)).world.ticks == 3


def test_a_speed_just_over_v_max_is_refused_with_the_excess() -> None:
    """‖(1.414214, 1.414214)‖ = 2.0000006 > 2 (eq. 1): refused, and the message shows
    why (it read "initial speed 2.000 m/s exceeds v_max 2.0 m/s")."""
    text = SMALL + "[[robots]]\npos = [0.0, 0.0]\nvel = [1.414214, 1.414214]\n"
    text += "[[robots]]\npos = [9.0, 9.0]\nvel = [0.0, 0.0]\n"
    with pytest.raises(
        ConfigError, match=r"2\.000000618\d* m/s exceeds v_max 2\.0 m/s by 6\.19e-07"
    ):
        _resolved(text.replace("robots = 4\n", ""))


# --------------------------------------------------------------- 2. delay bounds


@pytest.mark.parametrize("key", ["delay_s", "jitter_s"])
def test_a_huge_delay_or_jitter_is_refused(key: str) -> None:
    with pytest.raises(ValueError, match=rf"{key}\)?: must be <= {MAX_DELAY_S:g} s"):
        ChannelConfig.from_dict({key: 1e300})
    assert ChannelConfig.from_dict({key: MAX_DELAY_S}).to_dict()[key] == MAX_DELAY_S
    with pytest.raises(ConfigError, match=rf"\[channel\]: .*{key}"):
        _resolved(SMALL + f"[channel]\n{key} = 1e300\n")
    flag = "delay" if key == "delay_s" else "jitter"
    with pytest.raises(ConfigError, match=key):
        resolve(with_overrides(_cfg(SMALL), **{flag: 1e308}))
    with pytest.raises(ValueError, match=key):
        injection_to_event({"type": "channel", "channel": {key: 1e300}}, 1.0, 4)


# --------------------------------------------------------------- 3. shapes and types

_SHAPES = [
    ("world = 5", r"\[world\]: expected a table, got an integer"),
    ("world = [1, 2]", r"\[world\]: expected a table, got an array"),
    ("channel = [1, 2]", r"\[channel\]: expected a table"),
    ('channel = "none"', r"\[channel\]: expected a table, got a string"),
    ('agent = "safe"', r"\[agent\]: expected a table, got a string"),
    ("events = 5", r"\[\[events\]\]: expected an array of tables"),
    ("events = [1, 2]", r"\[\[events\]\]: expected an array of tables"),
    ('[events]\ntype = "kill"\nt = 1.0\nrobot = 0', r"\[\[events\]\]: expected an array of tables"),
    ("obstacles = 5", r"\[\[obstacles\]\]: expected an array of tables"),
    ("obstacles = [1, 2]", r"\[\[obstacles\]\]: expected an array of tables"),
    ("[obstacles]\npos = [1.0, 1.0]", r"\[\[obstacles\]\]: expected an array of tables"),
    ("robots = 3", r"\[\[robots\]\]: expected an array of tables"),
    ("[robots]\npos = [1.0, 1.0]", r"\[\[robots\]\]: expected an array of tables"),
    ('[[robots]]\npos = [0.0, 0.0]\nradius = "big"', r"\[\[robots\]\]\[0\]\.radius: expected a"),
    ("[[robots]]\npos = [0.0, 0.0]\nradius = [1.0]", r"\[\[robots\]\]\[0\]\.radius: expected a"),
    ("[[robots]]\npos = [0.0, 0.0]\nradius = true", r"\[\[robots\]\]\[0\]\.radius: expected a"),
    ("[world]\nv_init = [1.0, inf]", r"world\.v_init\[1\]: must be finite"),
    ("[world]\nv_init = [-inf, 1.0]", r"world\.v_init\[0\]: must be finite"),
    ('[world]\nv_init = "ab"', r"world\.v_init: expected \[lo, hi\]"),
    ("[world]\nv_init = [1.0]", r"world\.v_init: expected \[lo, hi\]"),
    ("[world]\nv_init = [1, 2, 3]", r"world\.v_init: expected \[lo, hi\]"),
    ("[world]\narea = [1, 2, 3]", r"world\.area: expected \[W, H\]"),
    ("[agent]\nl_max = 2.5", r"agent\.l_max: must be an integer in \[1, 32\], got 2\.5"),
    ('[agent]\nl_max = "8"', r"agent\.l_max: must be an integer in \[1, 32\], got '8'"),
    ("[agent]\ns_max = true", r"agent\.s_max: must be an integer"),
    ("name = 5\n[world]\nrobots = 2", r"name: expected a string"),
]


@pytest.mark.parametrize(("text", "message"), _SHAPES)
def test_a_section_of_the_wrong_shape_or_type_is_a_config_error(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _resolved(text)


def test_a_binary_scenario_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00[world]\x80\x81")
    with pytest.raises(ConfigError, match=r"scenario .*binary\.toml: not UTF-8 text"):
        load_scenario(path)


# --------------------------------------------------------------- 4. number bounds

_HUGE_OVERRIDES = [
    ({"duration": 1e9}, r"world\.duration: .*ticks"),
    ({"duration": 1e7}, r"world\.duration: .*ticks"),
    ({"comm_range": 1e160}, r"world\.comm_range: must be in \[1e-06, 1e\+06\] m"),
    ({"area": "1e160,1e160"}, r"area\[0\]: must be in \[1e-06, 1e\+06\] m"),
    ({"v_max": 1e308}, r"world\.v_max: must be in \[1e-06, 1000\] m/s"),
    ({"v_max": 1e-300}, r"world\.v_max: must be in \[1e-06, 1000\] m/s"),
    ({"a_max": 1e300}, r"world\.a_max: must be in \[1e-06, 1000\] m/s²"),
    ({"control_period": 1e-300, "beacon_period": 1e-300}, r"world\.(beacon|control)_period"),
]


@pytest.mark.parametrize(("over", "message"), _HUGE_OVERRIDES)
def test_a_number_out_of_the_input_bounds_is_a_config_error(over: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        with_overrides(_cfg(SMALL), **over)


_HUGE_TABLES = [
    ("[world]\nv_max = 1e308", r"world\.v_max: must be in"),
    ("[world]\nv_max = 1e-300", r"world\.v_max: must be in"),
    ("[world]\nv_init = [1e300, 2e300]", r"world\.v_init\[0\]: must be in"),
    ("[[robots]]\npos = [1e300, 0.0]", r"\[\[robots\]\]\[0\]\.pos\[0\]: must be in \[-1e\+06"),
    ("[[robots]]\npos = [0.0, 0.0]\ncomm_range = 1e300", r"\[\[robots\]\]\[0\]\.comm_range"),
    ("[[robots]]\npos = [0.0, 0.0]\nv_max = 1e300\na_max = 1e300", r"\[\[robots\]\]\[0\]\.v_max"),
    ("[[obstacles]]\npos = [1e300, 1e300]", r"\[\[obstacles\]\]\[0\]\.pos\[0\]: must be in"),
    ("[[obstacles]]\npos = [0.0, 0.0]\nvel = [1e300, 0.0]", r"\[\[obstacles\]\]\[0\]\.vel\[0\]"),
    ("[[obstacles]]\npos = [0.0, 0.0]\nradius = 1e300", r"\[\[obstacles\]\]\[0\]\.radius"),
]


@pytest.mark.parametrize(("text", "message"), _HUGE_TABLES)
def test_a_scenario_number_out_of_the_input_bounds_is_a_config_error(
    text: str, message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        _resolved(text)


def test_the_tick_bounds_are_what_the_docs_say() -> None:
    assert MAX_TICKS == 10_000_000 and MAX_ROBOT_TICKS == 100_000_000
    # At the bounds: fine.
    with_overrides(_cfg(SMALL), robots=1, duration=MAX_TICKS * 0.1)
    with pytest.raises(ConfigError, match="robots x ticks"):
        with_overrides(_cfg(SMALL), robots=100, duration=MAX_TICKS * 0.1)


def test_the_bounds_keep_the_extremes_of_valid_input() -> None:
    cfg = with_overrides(_cfg(SMALL), v_max=1e3, a_max=1e3, comm_range=1e6, sense_range=1e6)
    assert cfg.world.v_max == 1e3
    _resolved("[[robots]]\npos = [1e6, -1e6]\n[[obstacles]]\npos = [-1e6, 1e6]\nvel = [1e3, 0]")


# --------------------------------------------------------------- 5. run id from the name


def test_a_scenario_name_with_spaces_gives_a_valid_default_run_id(tmp_path: Path) -> None:
    cfg = _cfg(SMALL, name="my scenario!")
    assert cfg.name == "my-scenario-"
    # What the CLI builds as the default run id from the name:
    with_overrides(cfg, run_id=f"{cfg.name}-20250101-000000-1234")
    path = tmp_path / "a b.toml"
    path.write_text(SMALL)
    assert load_scenario(path).name == "a-b"
    long = _cfg(SMALL, name="x" * 200)
    assert len(long.name) <= 40
    assert _cfg(SMALL, name="paper.v2").name == "paper.v2"  # the CLI maps "." itself
    with pytest.raises(ConfigError, match=r"run_id: must match"):
        with_overrides(cfg, run_id="my scenario!")


# --------------------------------------------------------------- 6. obstacle keys


@pytest.mark.parametrize("key", ["radious = 10.0", 'shape = "square"'])
def test_an_unknown_obstacle_key_is_refused(key: str) -> None:
    with pytest.raises(ConfigError, match=r"\[\[obstacles\]\]\[0\]: unknown key"):
        _cfg(f"[[obstacles]]\npos = [50.0, 50.0]\n{key}\n")


def test_an_obstacle_needs_a_position() -> None:
    with pytest.raises(ConfigError, match=r"\[\[obstacles\]\]\[0\]\.pos: required"):
        _cfg("[[obstacles]]\nradius = 1.0\n")


# --------------------------------------------------------------- 7. placement messages


def test_the_area_a_failed_placement_suggests_is_big_enough_or_not_given() -> None:
    cfg = _cfg("[world]\nrobots = 30\nradius = 100.0\nmin_spacing = 0.5\n")
    with pytest.raises(ConfigError, match=r"placed only|cannot hold 30 robots") as info:
        resolve(cfg)
    found = re.search(r"--area (\d+),(\d+)", str(info.value))
    if found:
        resolve(with_overrides(cfg, area=f"{found[1]},{found[2]}"))


def test_the_unsafe_start_warning_names_robot_and_obstacle(
    caplog: pytest.LogCaptureFixture,
) -> None:
    text = "[[robots]]\npos = [0.0, 0.0]\nvel = [1.0, 0.0]\n"
    text += "[[robots]]\npos = [0.3, 0.0]\nvel = [-1.0, 0.0]\n"
    text += "[[robots]]\npos = [5.0, 5.0]\nvel = [0.0, 1.0]\n"
    text += "[[obstacles]]\npos = [5.0, 5.8]\nradius = 0.5\n"
    with caplog.at_level(logging.WARNING):
        _resolved(text)
    assert "robot 0–robot 1" in caplog.text
    assert "robot 2–obstacle 0" in caplog.text


def test_explicit_robots_far_outside_the_area_are_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    text = "[world]\narea = [20.0, 20.0]\n"
    text += "[[robots]]\npos = [5.0, 5.0]\n[[robots]]\npos = [500.0, 5.0]\n"
    with caplog.at_level(logging.WARNING):
        _resolved(text)
    assert "far outside the area" in caplog.text and "robot 1 at (500, 5)" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        resolve(load_scenario("ring"))  # -9..9 m around a 20 m area: near enough
    assert "far outside" not in caplog.text


# --------------------------------------------------------------- 8. config_from_json


def _resolved_json() -> dict:
    return json.loads(_resolved(SMALL).to_json())


def test_config_from_json_round_trips() -> None:
    cfg = _resolved(SMALL)
    assert config_from_json(cfg.to_json()) == cfg


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", r"config: not JSON"),
        ("[1, 2]", r"config: expected a JSON object, got an array"),
        ('"x"', r"config: expected a JSON object"),
    ],
)
def test_config_from_json_refuses_what_is_not_a_config(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config_from_json(text)


def _broken(edit: object) -> str:
    d = _resolved_json()
    edit(d)  # type: ignore[operator]
    return json.dumps(d)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("world"), r"config: missing key\(s\) \['world'\]"),
        (lambda d: d.update(extra=1), r"config: unknown key\(s\) \['extra'\]"),
        (lambda d: d.pop("run_id"), r"config: missing key\(s\) \['run_id'\]"),
        (lambda d: d["world"].update(bogus=1), r"\[world\]: unknown key\(s\) \['bogus'\]"),
        (lambda d: d["robots"][0].update(bogus=1), r"\[\[robots\]\]\[0\]: unknown key"),
        (lambda d: d["robots"][0].pop("pos"), r"\[\[robots\]\]\[0\]: missing key\(s\) \['pos'\]"),
        (lambda d: d.update(robots=5), r"\[\[robots\]\]: expected an array of tables"),
        (lambda d: d.update(channel={"loss": "bogus"}), r"\[channel\]: loss: unknown model"),
        (lambda d: d.update(channel=[1]), r"\[channel\]: expected a table"),
        (
            lambda d: d.update(events=[{"type": "kill", "t": 0.5, "robot": 42}]),
            re.escape("[[events]][0] (kill): names robot 42, but the run has 4 robots (0-3)"),
        ),
        (lambda d: d["robots"][0].update(pos=[float("nan"), 0.0]), r"robots\[0\]\.pos\[0\]"),
        (lambda d: d["robots"][0].update(radius=True), r"robots\[0\]\.radius"),
        (
            lambda d: d["obstacles"].append({"id": 0, "pos": [1, 1]}),
            r"\[\[obstacles\]\]\[0\]: missing",
        ),
        # no robots: a traceback from the channel (in process), an empty run (zenoh)
        (lambda d: d.update(robots=[]), r"config: robots: a resolved config lists every robot"),
    ],
)
def test_config_from_json_checks_what_resolve_checks(edit: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config_from_json(_broken(edit))


@pytest.mark.parametrize(
    ("events", "message"),
    [
        (
            '[[events]]\ntype = "blackout"\nt_start = 0.51\nt_end = 0.59\nrobots = [0]\n',
            r"\[\[events\]\]\[0\] \(blackout\): \[0.51, 0.59\) s holds no tick",
        ),
        (
            '[[events]]\ntype = "kill"\nt = 0.21\nrobot = 1\n'
            '[[events]]\ntype = "restart"\nt = 0.25\nrobot = 1\n',
            r"\[\[events\]\]\[0\] \(kill\): robot 1 is restarted at 0.25 s, before",
        ),
    ],
)
def test_events_that_no_tick_applies_are_refused(events: str, message: str) -> None:
    """They did nothing, and events.jsonl logged them as applied. With a coarser
    ΔT_c than the scenario's, a blackout that held a tick may hold none."""
    with pytest.raises(ConfigError, match=message):
        _resolved(SMALL + events)
    on_grid = SMALL + '[[events]]\ntype = "blackout"\nt_start = 0.6\nt_end = 0.7\nrobots = [0]\n'
    assert _resolved(on_grid).events
    with pytest.raises(ConfigError, match="holds no tick"):
        resolve(with_overrides(_cfg(on_grid), control_period=0.25, beacon_period=0.25))


def test_config_from_json_resolves_auto_packing() -> None:
    """agents_per_process = "auto" edited into a config.json: what resolve() makes of
    it (the launcher's arithmetic raised a TypeError on the string)."""
    d = _resolved_json()
    d["agents_per_process"] = "auto"
    cfg = config_from_json(json.dumps(d))
    assert cfg.agents_per_process == auto_packing(len(cfg.robots), clock=cfg.clock)


def test_config_from_json_keeps_a_config_without_faults() -> None:
    d = _resolved_json()
    d.pop("faults")
    cfg = config_from_json(json.dumps(d))
    assert cfg.faults == replace(cfg.faults)

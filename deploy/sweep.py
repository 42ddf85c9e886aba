"""What `swarm study` sweeps: keys, values, the study file, and the cases.

A **key** is either a dotted path into the scenario document — ``world.beacon_period``,
``agent.controller``, ``faults.max_restarts``, ``channel.p_gb`` — written into the
document before it becomes a config (:func:`deploy.config.config_from_dict`), or a
**shortcut** named like a ``swarm run`` flag (``loss``, ``beacon_period``, ``robots``,
``seed``, …) and applied afterwards exactly as the flag is
(:func:`deploy.config.with_overrides`: ``loss`` picks the loss model's parameters for a
mean rate, ``robots`` keeps the scenario's density while ``world.robots`` does not).
Values given as text are TOML scalars: ``0.5``, ``3``, ``true``, ``"safe"``, ``[10, 10]``;
a bare word is a string.

A study has fixed settings (``[set]`` of the study file, ``swarm run`` flags), swept
keys (``[sweep]``, ``--sweep``) and seeds. Where two sources set the same thing the
later one wins: the study file's ``[set]``, then its ``[sweep]``, then the command
line's flags, then its ``--sweep``.

A **case** is one combination of swept values (a seed included): a resolved config and
its digest, the SHA-256 of that config without its run id. A resumed study recognises
a finished case by that digest (deploy/study.py).

Nothing here starts a process or draws; :mod:`deploy.study` does.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import json
import logging
import math
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from deploy.config import (
    AgentConfig,
    FaultsConfig,
    SwarmConfig,
    WorldConfig,
    canonical,
    config_digest,
    config_from_dict,
    resolve,
    with_overrides,
)
from protocol.files import read_text_file
from world.metric_table import STUDY_COLUMNS, STUDY_PLOTS

__all__ = [
    "EXECUTORS",
    "MAX_CASES",
    "SHORTCUTS",
    "SWEEPS",
    "Case",
    "Plan",
    "Shortcut",
    "StudyError",
    "StudySpec",
    "check_key",
    "load_study_file",
    "merge_layers",
    "parse_sweep",
    "parse_sweeps",
    "parse_value",
    "plan_study",
    "scenario_document",
    "spec_to_toml",
    "split_values",
    "value_text",
]

EXECUTORS = ("local", "dask")
#: the most cases one study plans (each is a whole run; a typo such as --seeds 1000000
#: would otherwise resolve configs for hours before saying anything)
MAX_CASES = 100_000


class StudyError(ValueError):
    """A study's keys, values or file are invalid; the message names the key."""


# --------------------------------------------------------------------------- keys


@dataclass(frozen=True)
class Shortcut:
    """A `swarm run` flag usable as a study key.

    ``kw``: its :func:`with_overrides` argument; ``target``: what it sets (a scenario
    document path, or a config field that has none), for telling which keys collide;
    ``kind``: the type its value must have; ``replaces_model``: it rewrites the
    channel's loss model and its parameters (``loss``, ``loss_model``).
    """

    flag: str
    kw: str
    target: str
    kind: str
    replaces_model: bool = False


#: shortcut name -> what it is (the names of `swarm run`'s flags)
SHORTCUTS: dict[str, Shortcut] = {
    "robots": Shortcut("--robots", "robots", "world.robots", "int"),
    "area": Shortcut("--area", "area", "world.area", "area"),
    "seed": Shortcut("--seed", "seed", "world.seed", "int"),
    "duration": Shortcut("--duration", "duration", "world.duration", "float"),
    "beacon_period": Shortcut("--beacon-period", "beacon_period", "world.beacon_period", "float"),
    "control_period": Shortcut(
        "--control-period", "control_period", "world.control_period", "float"
    ),
    "comm_range": Shortcut("--comm-range", "comm_range", "world.comm_range", "float"),
    "sense_range": Shortcut("--sense-range", "sense_range", "world.sense_range", "float"),
    "loss": Shortcut("--loss", "loss", "loss", "float", replaces_model=True),
    "loss_model": Shortcut("--loss-model", "loss_model", "loss_model", "str", replaces_model=True),
    "delay": Shortcut("--delay", "delay", "channel.delay_s", "float"),
    "jitter": Shortcut("--jitter", "jitter", "channel.jitter_s", "float"),
    "controller": Shortcut("--controller", "controller", "agent.controller", "str"),
    "lmst_variant": Shortcut("--lmst-variant", "lmst_variant", "agent.lmst_variant", "str"),
    "clock": Shortcut("--clock", "clock", "clock", "str"),
    "backend": Shortcut("--backend", "backend", "backend", "str"),
    "agents_per_process": Shortcut(
        "--agents-per-process", "agents_per_process", "agents_per_process", "packing"
    ),
    "deadline": Shortcut("--deadline", "deadline_s", "deadline_s", "float"),
    "on_agent_failure": Shortcut(
        "--on-agent-failure", "on_agent_failure", "faults.on_agent_failure", "str"
    ),
    "max_restarts": Shortcut("--max-restarts", "max_restarts", "faults.max_restarts", "int"),
}

#: sweepable shortcut -> its `swarm run` flag
SWEEPS: dict[str, str] = {name: s.flag for name, s in SHORTCUTS.items()}

#: argparse destination of a `swarm run` flag -> its shortcut (``--deadline`` is deadline_s)
FLAG_DESTS: dict[str, str] = {s.kw: name for name, s in SHORTCUTS.items()}

_SECTIONS: dict[str, type] = {"world": WorldConfig, "agent": AgentConfig, "faults": FaultsConfig}
_CHANNEL_DELAY = ("delay_s", "jitter_s")


def _channel_keys() -> dict[str, str]:
    """Every key a [channel] table may hold, with its kind (world/channel.py's models)."""
    from world.channel import Bernoulli, DistanceLoss, GilbertElliott, NoLoss

    keys = {"loss": "str", **dict.fromkeys(_CHANNEL_DELAY, "float")}
    for model in (NoLoss, Bernoulli, GilbertElliott, DistanceLoss):
        keys.update(dict.fromkeys((f.name for f in fields(model)), "float"))
    return keys


def _field_kind(cls: type, name: str) -> str:
    """The kind of a config field from its annotation (``"float"``, ``"int"``, …)."""
    annotation = str(next(f.type for f in fields(cls) if f.name == name))
    if annotation.startswith("tuple"):
        return "pair"
    return annotation.split("|")[0].strip()


def section_keys(section: str) -> dict[str, str]:
    """The keys of a scenario table (``world``, ``agent``, ``faults``, ``channel``) and
    their kinds."""
    if section == "channel":
        return _channel_keys()
    cls = _SECTIONS[section]
    return {f.name: _field_kind(cls, f.name) for f in fields(cls)}


#: the scenario's arrays of tables, whose items a key names by index (obstacles.0.radius)
ITEM_ARRAYS = ("robots", "obstacles", "events")

_WHERE_KEYS = (
    f"{', '.join(t + '.*' for t in (*_SECTIONS, 'channel'))}, or a field of an item of "
    f"{', '.join(f'[[{a}]]' for a in ITEM_ARRAYS)} by its index (obstacles.0.radius)"
)


def item_key(key: str) -> tuple[str, int, str] | None:
    """(array, index, field) of a key like ``obstacles.0.radius``, else None."""
    parts = key.split(".")
    if len(parts) == 3 and parts[0] in ITEM_ARRAYS and parts[1].isdigit() and parts[2]:
        return parts[0], int(parts[1]), parts[2]
    return None


def check_key(key: str, use: str = "sweep") -> str:
    """``key`` if it is a shortcut, a dotted scenario key or a field of an indexed item
    (whose field, like a value's range, is the config's to check), else a StudyError
    naming it and what there is; ``use``: ``"sweep"`` or ``"set"``, what it is for."""
    if key in SHORTCUTS or item_key(key) is not None:
        return key
    section, dot, name = key.partition(".")
    nope = "not sweepable" if use == "sweep" else "not a key a study can set"
    if not dot:
        raise StudyError(
            f"{key}: {nope}; choose a shortcut ({', '.join(sorted(SHORTCUTS))}) "
            f"or a scenario key: {_WHERE_KEYS}"
        )
    if section not in (*_SECTIONS, "channel"):
        raise StudyError(f"{key}: {nope}; scenario keys are {_WHERE_KEYS}")
    known = section_keys(section)
    if name not in known:
        raise StudyError(f"{key}: no such key in [{section}]; known: {', '.join(sorted(known))}")
    return key


def _kind(key: str) -> str:
    if key in SHORTCUTS:
        return SHORTCUTS[key].kind
    if item_key(key) is not None:
        return "any"  # an item's fields differ by kind of event: the config checks them
    section, _, name = key.partition(".")
    return section_keys(section)[name]


def _target(key: str) -> str:
    return SHORTCUTS[key].target if key in SHORTCUTS else key


def _is_model_key(key: str) -> bool:
    section, _, name = key.partition(".")
    return section == "channel" and name not in _CHANNEL_DELAY


def collide(a: str, b: str) -> bool:
    """Whether keys ``a`` and ``b`` set the same thing (``beacon_period`` and
    ``world.beacon_period``; ``loss`` and any ``channel.*`` of the loss model)."""
    if _target(a) == _target(b):
        return True
    for x, y in ((a, b), (b, a)):
        if x in SHORTCUTS and SHORTCUTS[x].replaces_model and _is_model_key(y):
            return True
    return False


def is_seed(key: str) -> bool:
    return _target(key) == "world.seed"


# --------------------------------------------------------------------------- values


def parse_value(text: str) -> Any:
    """A value from its text as a TOML scalar (``0.5``, ``3``, ``true``, ``"a"``,
    ``[1, 2]``); text that is not TOML (a bare word) is the string itself."""
    text = text.strip()
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def value_text(value: Any) -> str:
    """The text of a value in tables and file names: ``0.5``, ``3``, ``true``, ``safe``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(value_text(v) for v in value) + "]"
    return str(value)


def split_values(text: str) -> list[str]:
    """``"0,0.1,[1,2]"`` -> ``["0", "0.1", "[1,2]"]``: commas inside brackets or quotes
    do not split."""
    parts: list[str] = []
    depth, quote, start = 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts if p.strip()]


_KIND_TEXT = {
    "float": "a number",
    "int": "an integer",
    "str": "a string",
    "bool": "true or false",
    "pair": "[x, y]",
    "area": "[W, H] or W,H",
    "packing": "an integer or 'auto'",
}


def check_value(key: str, value: Any) -> Any:
    """``value`` if it has the kind ``key`` needs (ranges are the config's to check),
    else a StudyError naming the key."""
    kind = _kind(key)
    number = isinstance(value, int | float) and not isinstance(value, bool)
    ok = {
        "float": number and (not isinstance(value, float) or math.isfinite(value)),
        "int": isinstance(value, int) and not isinstance(value, bool),
        "str": isinstance(value, str),
        "bool": isinstance(value, bool),
        "pair": isinstance(value, list | tuple) and len(value) == 2,
        "area": isinstance(value, str) or (isinstance(value, list | tuple) and len(value) == 2),
        "packing": value == "auto" or (isinstance(value, int) and not isinstance(value, bool)),
    }.get(kind, True)
    if not ok:
        raise StudyError(f"{key}: expected {_KIND_TEXT.get(kind, kind)}, got {value!r}")
    return value


def parse_sweep(spec: str) -> tuple[str, list[Any]]:
    """``"NAME=V1,V2"`` -> (NAME, [values]); NAME a shortcut (``beacon-period`` is
    ``beacon_period``) or a dotted scenario key."""
    if "=" not in spec:
        raise StudyError(f"--sweep {spec!r}: expected NAME=V1,V2,...")
    name, text = spec.split("=", 1)
    name = name.strip()
    if "." not in name:
        name = name.replace("-", "_")
    check_key(name)
    values = [check_value(name, parse_value(v)) for v in split_values(text)]
    if not values:
        raise StudyError(f"--sweep {name}: no values")
    return name, values


def parse_sweeps(specs: Sequence[str], seeds: int) -> tuple[list[str], list[dict[str, str]]]:
    """``NAME=V1,V2`` specs -> (swept names, the product of cases as text); seeds
    0..seeds-1 are swept last unless a seed is swept."""
    sweep: dict[str, list[Any]] = {}
    for spec in specs:
        name, values = parse_sweep(spec)
        clash = next((k for k in sweep if collide(k, name)), None)
        if clash is not None:
            raise StudyError(
                f"--sweep {name}: given twice"
                if clash == name
                else f"--sweep {name}: {clash} sets the same thing"
            )
        sweep[name] = values
    if not any(is_seed(k) for k in sweep):
        sweep["seed"] = list(range(seeds))
    names = list(sweep)
    cases = [
        {k: value_text(v) for k, v in zip(names, combo, strict=True)}
        for combo in itertools.product(*sweep.values())
    ]
    return names, cases


# --------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class StudySpec:
    """A whole study, as the study file and the command line give it.

    ``fixed``: key -> value for every case; ``sweep``: key -> values, cases are their
    product in this order; ``seeds``: a count (0..n-1, or from a fixed seed S: S..S+n-1)
    or a list, swept last unless a seed key is swept; ``metrics``: what to plot
    (default: the metrics flagged *plot* in world/metric_table.py); ``x``/``group``:
    the plots' axis and grouping (default: the first swept key, the others);
    ``case_timeout_s``: a case still running this long (s) is interrupted and recorded
    as timed out (None: no limit).
    """

    scenario: str | None = None
    fixed: dict[str, Any] = field(default_factory=dict)
    sweep: dict[str, list[Any]] = field(default_factory=dict)
    seeds: int | list[int] | None = None
    metrics: tuple[str, ...] = ()
    x: str | None = None
    group: tuple[str, ...] | None = None
    executor: str = "local"
    jobs: int | None = None  # cases side by side; None: 1 here, one per core for dask
    scheduler: str | None = None
    retries: int = 2
    case_figures: bool = False
    case_timeout_s: float | None = None

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise StudyError(f"executor: must be one of {EXECUTORS}, got {self.executor!r}")
        if self.scheduler is not None and (
            not isinstance(self.scheduler, str) or not self.scheduler.strip()
        ):
            raise StudyError(
                f"scheduler: expected an address tcp://HOST:PORT, got {self.scheduler!r}"
            )
        timeout = self.case_timeout_s
        if timeout is not None and (
            isinstance(timeout, bool)
            or not isinstance(timeout, int | float)
            or not math.isfinite(timeout)
            or timeout <= 0
        ):
            raise StudyError(f"case_timeout_s: expected seconds > 0, got {timeout!r}")
        if not isinstance(self.case_figures, bool):
            raise StudyError(f"case_figures: expected true or false, got {self.case_figures!r}")
        if self.x is not None and not isinstance(self.x, str):
            raise StudyError(f"x: expected the name of a swept key, got {self.x!r}")
        if self.jobs is not None:  # not given: the executor's default
            _count_at_least("jobs", self.jobs, 1)
        _count_at_least("retries", self.retries, 0)
        _distinct("metrics", self.metrics, "each is a plot")
        unknown = [m for m in self.metrics if m not in STUDY_COLUMNS]
        if unknown:
            raise StudyError(
                f"metrics: {unknown[0]!r} is not a study column; choose from "
                f"{', '.join(STUDY_COLUMNS)}"
            )
        for key, values in self.sweep.items():
            _distinct(f"sweep {key}", values)
        seeds = self.seeds
        if isinstance(seeds, list):
            if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
                raise StudyError(f"seeds: expected a count or a list of integers, got {seeds!r}")
            _distinct("seeds", seeds)
        elif seeds is not None and (isinstance(seeds, bool) or not isinstance(seeds, int)):
            raise StudyError(f"seeds: expected a count or a list of integers, got {seeds!r}")
        elif seeds is not None and seeds < 1:
            raise StudyError(f"seeds: must be >= 1, got {seeds}")
        elif seeds is not None and seeds > MAX_CASES:
            raise StudyError(f"seeds: at most {MAX_CASES} (cases in one study), got {seeds}")

    @property
    def plot_metrics(self) -> tuple[str, ...]:
        return self.metrics or STUDY_PLOTS


def _count_at_least(name: str, value: object, least: int) -> None:
    """A StudyError unless ``value`` is an integer >= ``least``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise StudyError(f"{name}: must be >= {least} (an integer), got {value!r}")


def _distinct(where: str, values: Sequence[Any], each: str = "each value is a case") -> None:
    """A StudyError naming the first value given twice in ``values`` (``1`` and ``1.0``
    alike): a repeated value would be one run counted as several cases (``each``: what
    one value makes, for the message)."""
    seen: set[str] = set()
    for value in values:
        text = json.dumps(canonical(value), sort_keys=True)
        if text in seen:
            raise StudyError(f"{where}: {value_text(value)} is given twice ({each})")
        seen.add(text)


_FILE_KEYS = {
    "scenario",
    "seeds",
    "metrics",
    "x",
    "group",
    "executor",
    "jobs",
    "scheduler",
    "retries",
    "case_figures",
    "case_timeout_s",
    "set",
    "sweep",
}
#: shortcuts the study file may give at its top level (the rest go under [set])
_FILE_SHORTCUTS = ("backend", "clock")


def _flatten(table: Mapping[str, Any], where: str, *, lists: bool, prefix: str = "") -> dict:
    """``{"world": {"beacon_period": v}}`` -> ``{"world.beacon_period": v}`` (TOML's
    dotted keys and sub-tables alike); in [sweep] every value must be a list."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            inner = _flatten(value, where, lists=lists, prefix=name + ".")
            if twice := sorted(inner.keys() & out.keys()):
                raise StudyError(
                    f"[{where}] {twice[0]}: given twice (a quoted dotted key and a table)"
                )
            out.update(inner)
            continue
        if name in out:
            raise StudyError(f"[{where}] {name}: given twice (a quoted dotted key and a table)")
        check_key(name, "sweep" if lists else "set")
        if lists:
            if not isinstance(value, list) or not value:
                raise StudyError(f"[{where}] {name}: expected a non-empty list of values")
            out[name] = [check_value(name, v) for v in value]
        else:
            out[name] = check_value(name, value)
    return out


def _names(value: Any, where: str) -> tuple[str, ...]:
    """A name or a list of names (``metrics``, ``group``) as a tuple."""
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list | tuple) or not all(isinstance(v, str) for v in items):
        raise StudyError(f"{where}: expected a name or a list of names, got {value!r}")
    return tuple(items)


def load_study_file(path: Path | str) -> StudySpec:
    """A study file (TOML) -> StudySpec; a relative ``scenario`` path is relative to
    the file."""
    p = Path(path)
    try:
        doc = tomllib.loads(read_text_file(p))
    except OSError as exc:
        raise StudyError(f"study file {p}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError:
        raise StudyError(f"study file {p}: not a TOML file (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"study file {p}: invalid TOML: {exc}") from exc
    unknown = sorted(set(doc) - _FILE_KEYS - set(_FILE_SHORTCUTS))
    if unknown:
        raise StudyError(
            f"study file {p}: unknown key(s) {unknown}; known: "
            f"{sorted(_FILE_KEYS | set(_FILE_SHORTCUTS))}"
        )
    for table in ("set", "sweep"):
        if not isinstance(doc.get(table, {}), dict):
            raise StudyError(
                f"study file {p}: {table}: expected a table ([{table}] with key = value"
                f"{'s' if table == 'sweep' else ''} lines), got {doc[table]!r}"
            )
    fixed = _flatten(doc.get("set", {}), "set", lists=False)
    for name in _FILE_SHORTCUTS:
        if name in doc:
            fixed[name] = check_value(name, doc[name])
    scenario = doc.get("scenario")
    if scenario is not None:
        if not isinstance(scenario, str):
            raise StudyError(f"study file {p}: scenario: expected a name or a path")
        relative = p.parent / scenario
        if not Path(scenario).is_absolute() and relative.is_file():
            scenario = str(relative)
    group = doc.get("group")
    try:
        return StudySpec(
            scenario=scenario,
            fixed=fixed,
            sweep=_flatten(doc.get("sweep", {}), "sweep", lists=True),
            seeds=doc.get("seeds"),
            metrics=_names(doc.get("metrics", ()), "metrics"),
            x=doc.get("x"),
            group=None if group is None else _names(group, "group"),
            executor=doc.get("executor", "local"),
            jobs=doc.get("jobs"),
            scheduler=doc.get("scheduler"),
            retries=doc.get("retries", 2),
            case_figures=doc.get("case_figures", False),
            case_timeout_s=doc.get("case_timeout_s"),
        )
    except StudyError as exc:
        raise StudyError(f"study file {p}: {exc}") from exc


def merge_layers(
    layers: Iterable[tuple[str, Mapping[str, Any]]],
    replaced: list[tuple[str, str]] | None = None,
) -> tuple[dict, dict]:
    """Fixed settings and sweeps from layers ``("set" | "sweep", {key: value(s)})``,
    lowest first: a layer's key replaces the keys of earlier layers it collides with
    (in place when it is the same key). Two colliding keys in one layer are an error.
    Returns (fixed, sweep); each other key a later one replaced is appended to
    ``replaced`` as (earlier key, later key)."""
    merged: list[tuple[str, str, Any]] = []
    for kind, layer in layers:
        keys = list(layer)
        for i, a in enumerate(keys):
            for b in keys[:i]:
                if collide(a, b):
                    raise StudyError(f"{a} and {b} set the same thing")
        for key in keys:
            entry = (key, kind, layer[key])
            pos = next((i for i, e in enumerate(merged) if e[0] == key), None)
            if pos is not None:
                merged[pos] = entry
            dropped = [e[0] for e in merged if e[0] != key and collide(e[0], key)]
            if replaced is not None:
                replaced += [(old, key) for old in dropped]
            merged = [e for e in merged if e[0] == key or e[0] not in dropped]
            if pos is None:
                merged.append(entry)
    fixed = {k: v for k, kind, v in merged if kind == "set"}
    sweep = {k: v for k, kind, v in merged if kind == "sweep"}
    return fixed, sweep


# --------------------------------------------------------------------------- the cases


def scenario_document(ref: str | None) -> tuple[dict[str, Any], str]:
    """The scenario document (TOML as a dict) and its name, found as
    :func:`deploy.config.load_scenario` finds it: a file, else a shipped scenario by
    name (default: the paper's)."""
    shipped = resources.files("deploy.scenarios")
    if ref is None:
        text, source = shipped.joinpath("paper.toml").read_text(), "paper.toml"
    elif Path(ref).is_file():
        try:
            text, source = read_text_file(ref), ref
        except OSError as exc:
            raise StudyError(f"scenario {ref}: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise StudyError(f"scenario {ref}: not a TOML file (not UTF-8 text)") from None
    else:
        name = Path(ref).name
        item = shipped.joinpath(name if Path(name).suffix else name + ".toml")
        if not item.is_file():
            raise StudyError(f"scenario: no such file {ref} (and no shipped scenario)")
        text, source = item.read_text(), item.name
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"scenario {source}: invalid TOML: {exc}") from exc
    return doc, str(doc.get("name", Path(source).stem))


def case_config(
    doc: Mapping[str, Any], name: str, settings: Mapping[str, Any], run_id: str = "run"
) -> SwarmConfig:
    """The resolved config of the scenario document ``doc`` with ``settings`` (key ->
    value): dotted keys are written into the document, then shortcuts are applied as
    `swarm run`'s flags are, then the robots are placed."""
    doc = copy.deepcopy(dict(doc))
    over: dict[str, Any] = {}
    for key, value in settings.items():
        if key in SHORTCUTS:
            over[SHORTCUTS[key].kw] = value
        else:
            _table_of(doc, key)[key.rpartition(".")[2]] = (
                list(value) if isinstance(value, tuple) else value
            )
    for key in settings:
        _check_model_key(doc, name, key)
    try:
        cfg = with_overrides(config_from_dict(doc, name=name), **over, run_id=run_id)
        return resolve(cfg)
    except (TypeError, ValueError, ArithmeticError) as exc:  # ConfigError is a ValueError
        # ArithmeticError: a value the config takes but cannot place robots with
        # (world.v_init = [1, inf] overflows the sampler)
        raise StudyError(str(exc) or type(exc).__name__) from exc


def _table_of(doc: dict[str, Any], key: str) -> dict[str, Any]:
    """The table of the scenario document ``doc`` that ``key`` writes into: ``[world]``
    for world.beacon_period (made if missing), the first ``[[obstacles]]`` for
    obstacles.0.radius (which must be there)."""
    item = item_key(key)
    if item is None:
        section = key.partition(".")[0]
        table = doc.setdefault(section, {})
        if not isinstance(table, dict):
            raise StudyError(f"{key}: the scenario's [{section}] is not a table")
        return table
    array, index, _ = item
    items = doc.get(array)
    n = len(items) if isinstance(items, list) else 0
    if not (index < n and isinstance(items[index], dict)):  # type: ignore[index]
        has = f"items {array}.0 to {array}.{n - 1}" if n else "none"
        raise StudyError(f"{key}: no such item; the scenario's [[{array}]] has {has}")
    return items[index]  # type: ignore[index, no-any-return]


def _check_model_key(doc: Mapping[str, Any], name: str, key: str) -> None:
    """A StudyError, saying how a study sets the model, for a channel key of another
    loss model than the case's (channel.p_gb on a scenario without loss)."""
    from world.channel import loss_model_of, required_keys

    section, _, param = key.partition(".")
    owner = loss_model_of(param) if section == "channel" else None
    channel = doc.get("channel")
    channel = channel if isinstance(channel, dict) else {}
    model = channel.get("loss", "none")
    if owner is None or model == owner or required_keys(model) is None:
        return  # a key of no model, or one the case's model has: the config's to judge
    needs = required_keys(owner) or ()
    others = [f"channel.{k}=…" for k in needs if k != param and k not in channel]
    raise StudyError(
        f"{key}: a key of loss model {owner!r}, and the channel of scenario {name!r} "
        f'is {model!r}: sweep it on a scenario whose [channel] has loss = "{owner}" '
        f"(--scenario FILE), or set that model in every case too: --sweep channel.loss={owner}"
        + "".join(f" --sweep {o}" for o in others)
        + " (docs/studies.md)"
    )


def sizes_text(sizes: Mapping[str, int]) -> str:
    """How many values each swept key has: "2 beacon_period values × 1 seed value"."""
    return " × ".join(f"{n} {k} value{'' if n == 1 else 's'}" for k, n in sizes.items())


@dataclass(frozen=True)
class Case:
    """One row of the study: its position in the product, its swept values, and the
    run it is. Cases that resolve to the same config share one run."""

    index: int
    params: dict[str, Any]
    config: SwarmConfig
    digest: str

    @property
    def id(self) -> str:
        """The run's directory name under ``cases/`` (the digest's first 12 hex digits)."""
        return self.digest[:12]

    @property
    def label(self) -> str:
        return " ".join(f"{k}={value_text(v)}" for k, v in self.params.items())


@dataclass(frozen=True)
class Plan:
    """The cases of a study: ``names`` the swept keys in order, ``seed_key`` the one
    that is the seed (aggregated over), ``x`` and ``group`` the plots' axes."""

    spec: StudySpec
    scenario_name: str
    names: tuple[str, ...]
    seed_key: str
    fixed: dict[str, Any]
    cases: tuple[Case, ...]

    @property
    def by(self) -> tuple[str, ...]:
        """The keys that make a parameter combination (everything swept but the seed)."""
        return tuple(n for n in self.names if n != self.seed_key)

    @property
    def x(self) -> str:
        if self.spec.x is not None:
            return self.spec.x
        return self.by[0] if self.by else self.seed_key

    @property
    def group(self) -> tuple[str, ...]:
        if self.spec.group is not None:
            return self.spec.group
        return tuple(n for n in self.by if n != self.x)

    @property
    def runs(self) -> dict[str, Case]:
        """The distinct runs: id -> the first case that is it."""
        out: dict[str, Case] = {}
        for case in self.cases:
            out.setdefault(case.id, case)
        return out


def _seed_sweep(spec: StudySpec, fixed: dict[str, Any], sweep: dict) -> tuple[dict, dict]:
    """Add the seeds as the last swept key ``seed`` (unless a seed is swept)."""
    if any(is_seed(k) for k in sweep):
        return fixed, sweep
    fixed_seed = next((k for k in fixed if is_seed(k)), None)
    if fixed_seed is not None and isinstance(spec.seeds, list):
        raise StudyError(
            f"{fixed_seed} {value_text(fixed[fixed_seed])} with seeds {value_text(spec.seeds)}: "
            "a fixed seed is where a count of seeds starts; give the list alone"
        )
    start = int(fixed.pop(fixed_seed)) if fixed_seed is not None else 0
    seeds = spec.seeds if spec.seeds is not None else 1
    values = list(seeds) if isinstance(seeds, list) else list(range(start, start + seeds))
    return fixed, {**sweep, "seed": values}


def plan_study(spec: StudySpec, progress: Callable[[int, int], None] | None = None) -> Plan:
    """Every case of ``spec``, resolved and digested; a StudyError names the key or
    the case that is invalid. ``progress(done, total)`` is called after each case
    (resolving thousands of robots' placements takes a while)."""
    doc, name = scenario_document(spec.scenario)
    fixed, sweep = _seed_sweep(spec, dict(spec.fixed), dict(spec.sweep))
    names = tuple(sweep)
    seed_key = next(k for k in names if is_seed(k))
    for axis in (spec.x, *(spec.group or ())):
        if axis is not None and axis not in names:
            raise StudyError(f"plot axis {axis!r}: not a swept key ({', '.join(names)})")
    total = math.prod(len(v) for v in sweep.values())
    if total > MAX_CASES:
        sizes = sizes_text({k: len(v) for k, v in sweep.items()})
        raise StudyError(f"{total} cases ({sizes}): at most {MAX_CASES} in one study")
    with _once(logging.getLogger("deploy.config")):
        cases = _resolve_cases(doc, name, fixed, sweep, total, progress)
    return Plan(spec, name, names, seed_key, fixed, tuple(cases))


class _Once(logging.Filter):
    """Lets each distinct message through once: a scenario's warning (an event after
    the end of the run, …) is the same for every case, and was said once per case."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[tuple[int, str]] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.levelno, record.getMessage())
        if key in self.seen:
            return False
        self.seen.add(key)
        return True


@contextlib.contextmanager
def _once(logger: logging.Logger) -> Iterator[None]:
    once = _Once()
    logger.addFilter(once)
    try:
        yield
    finally:
        logger.removeFilter(once)


def _resolve_cases(
    doc: Mapping[str, Any],
    name: str,
    fixed: dict[str, Any],
    sweep: dict[str, list[Any]],
    total: int,
    progress: Callable[[int, int], None] | None,
) -> list[Case]:
    names = tuple(sweep)
    cases = []
    for index, combo in enumerate(itertools.product(*sweep.values())):
        params = dict(zip(names, combo, strict=True))
        try:
            cfg = case_config(doc, name, {**fixed, **params})
        except StudyError as exc:
            where = ", ".join(f"{k}={value_text(v)}" for k, v in params.items())
            raise StudyError(f"case {where}: {exc}") from exc
        digest = config_digest(cfg)
        cfg = replace(cfg, run_id=f"study-{digest[:12]}")
        cases.append(Case(index, params, cfg, digest))
        if progress is not None:
            progress(index + 1, total)
    return cases


# --------------------------------------------------------------------------- writing it down


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise StudyError(f"cannot write {value!r} to a study file")


def spec_to_toml(spec: StudySpec) -> str:
    """The study file of ``spec`` (``swarm study --file`` reads it back to the same
    study): what the study directory keeps as ``study.toml``."""
    lines = ["# swarm study --file study.toml (docs/studies.md)"]
    if spec.scenario is not None:
        scenario = spec.scenario
        if Path(scenario).is_file():
            scenario = str(Path(scenario).resolve())
        lines.append(f"scenario = {_toml(scenario)}")
    if spec.seeds is not None:
        lines.append(f"seeds = {_toml(spec.seeds)}")
    if spec.metrics:
        lines.append(f"metrics = {_toml(list(spec.metrics))}")
    if spec.x is not None:
        lines.append(f"x = {_toml(spec.x)}")
    if spec.group is not None:
        lines.append(f"group = {_toml(list(spec.group))}")
    lines += [
        f"executor = {_toml(spec.executor)}",
        f"retries = {spec.retries}",
        f"case_figures = {_toml(spec.case_figures)}",
    ]
    if spec.jobs is not None:
        lines.append(f"jobs = {spec.jobs}")
    if spec.case_timeout_s is not None:
        lines.append(f"case_timeout_s = {_toml(spec.case_timeout_s)}")
    if spec.scheduler:
        lines.append(f"scheduler = {_toml(spec.scheduler)}")
    lines += ["", "[set]"]
    lines += [f"{json.dumps(k)} = {_toml(v)}" for k, v in spec.fixed.items()]
    lines += ["", "[sweep]"]
    lines += [f"{json.dumps(k)} = {_toml(v)}" for k, v in spec.sweep.items()]
    return "\n".join(lines) + "\n"

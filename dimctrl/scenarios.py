"""Perturbation scenarios: the "real" robots that a nominal policy is taken to.

A scenario is a TOML file, validated into a :class:`Scenario`. It changes the compiled
MuJoCo model by MuJoCo names and can delay actions or add observation noise::

    name = "ip-heavy-pole"                # optional; defaults to the file name
    env = "InvertedPendulum-v5"           # optional; the environment it is written for
    description = "Pole five times heavier."

    [body_mass]                           # inertia is scaled with the mass
    pole = 5.0                            # a number is a scale factor
    cart = { add = 2.0 }                  # or add a constant (kg)

    [geom_friction]                       # sliding friction coefficient
    "*" = { scale = [0.5, 1.5] }          # "*" is every element; [low, high] is drawn per episode

    [joint_damping]
    hinge = { scale = [0.5, 2.0], dist = "loguniform" }

    [joint_armature]                      # reflected rotor inertia added to a joint
    hinge = 3.0

    [joint_frictionloss]                  # dry friction of a joint (a gearbox's), N m or N
    "*" = { add = 0.5 }

    [actuator_gear]                       # actuator strength
    slide = 0.5                           # unnamed actuators go by the joint they drive

    [action]
    delay = 1                             # the robot applies the action of k steps ago
    announced = false                     # and its datasheet does not say so (default: true)
    range = 0.6                           # its actuators reach 0.6x the simulator's range
    slew = 0.05                           # and change by at most 5% of the full range a step

    [observation]
    noise_std = 0.01                      # Gaussian sensor noise; a number or [low, high]

A top-level ``at_step = 300`` puts the model changes in force from that control step of each
episode on (the nominal robot before it): a robot that changes while it runs.

Scale factors and offsets act on nominal values stored once (:class:`ModelPerturber`), so
repeated application never compounds. A range is drawn once per episode, shared by all
elements its entry names.
"""

from __future__ import annotations

import itertools
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import mujoco
import numpy as np

from dimctrl.errors import ScenarioError, UnknownNameError

JOINT_ARRAYS = {
    "joint_damping": "dof_damping",
    "joint_armature": "dof_armature",
    "joint_frictionloss": "dof_frictionloss",
}
"""The tables whose rows are a joint's degrees of freedom, and their ``MjModel`` arrays."""
_MODEL_ARRAY = {
    "body_mass": "body_mass",
    "geom_friction": "geom_friction",
    **JOINT_ARRAYS,
    "actuator_gear": "actuator_gear",
}
"""The ``MjModel`` array behind each table (body inertia follows the mass, see apply)."""

FIELDS = tuple(_MODEL_ARRAY)
MAX_DELAY = 100
"""The longest action delay, in control steps, a scenario (or a controller) takes."""
"""Model quantities a scenario can change, as TOML table names."""

_TOP_KEYS = {"name", "env", "description", "at_step", *FIELDS, "action", "observation"}
Distribution = Literal["uniform", "loguniform"]


@dataclass(frozen=True)
class Range:
    """A value drawn per episode from ``[low, high]``."""

    low: float
    high: float
    dist: Distribution = "uniform"

    def draw(self, rng: np.random.Generator) -> float:
        """One draw from the range."""
        if self.dist == "loguniform":
            return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))
        return float(rng.uniform(self.low, self.high))

    def describe(self) -> str:
        return f"[{self.low:g}, {self.high:g}]" + (" log-uniform" if self.dist == "loguniform" else "")


Value = float | Range


def _draw(value: Value, rng: np.random.Generator) -> float:
    return value.draw(rng) if isinstance(value, Range) else float(value)


def _describe(value: Value) -> str:
    return value.describe() if isinstance(value, Range) else f"{value:g}"


@dataclass(frozen=True)
class Change:
    """One entry of a model table: ``field[target] (scale | add) value``."""

    field: str
    target: str
    op: Literal["scale", "add"]
    value: Value

    def describe(self) -> str:
        verb = "x" if self.op == "scale" else "+"
        return f"{self.field}[{self.target}] {verb}{_describe(self.value)}"


@dataclass(frozen=True)
class Scenario:
    """A validated perturbation scenario.

    Attributes
    ----------
    name : str
        Scenario name (file name unless the file says otherwise).
    env : str or None
        Environment id the scenario is written for; None means any.
    description : str
        One line for humans.
    changes : tuple of Change
        Model changes, applied in order.
    action_delay : int
        Steps by which actions reach the robot late (0: none).
    delay_announced : bool
        Whether the robot's facts tell a controller the delay (False: it must find it).
    action_range : float
        Share of the simulator's actuator range the robot's actuators reach (1: all);
        commands beyond it are clipped, around the range's centre.
    action_slew : float or None
        Largest change of the applied command per step, as a share of the full range
        (None: no limit).
    observation_noise : float or Range
        Standard deviation of additive Gaussian observation noise.
    at_step : int
        The control step of each episode from which the model changes are in force (0: from
        the start; later: the robot changes during the episode, a payload picked up, a motor
        that weakens).
    source : Path or None
        The file it was loaded from.
    """

    name: str
    env: str | None = None
    description: str = ""
    changes: tuple[Change, ...] = ()
    action_delay: int = 0
    delay_announced: bool = True
    action_range: float = 1.0
    action_slew: float | None = None
    observation_noise: Value = 0.0
    at_step: int = 0
    source: Path | None = field(default=None, compare=False)

    @property
    def is_nominal(self) -> bool:
        """True when the scenario changes nothing."""
        noise = self.observation_noise
        no_noise = not isinstance(noise, Range) and noise == 0.0
        limits = self.action_range == 1.0 and self.action_slew is None
        return not self.changes and self.action_delay == 0 and no_noise and limits

    def actuator_limits(self, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The robot's actuator range ``(low, high)`` and largest change per step (None: no
        limit), from the simulator's range ``[low, high]``: ``action_range`` of it around its
        centre, ``action_slew`` of its width."""
        low, high = np.asarray(low), np.asarray(high)
        centre, half = (high + low) / 2, (high - low) / 2
        slew = None if self.action_slew is None else self.action_slew * (high - low)
        return centre - self.action_range * half, centre + self.action_range * half, slew

    def sample(self, rng: np.random.Generator) -> dict[str, float]:
        """Draw this episode's values: one per change, plus the noise level.

        Returns
        -------
        dict
            Keys are :meth:`Change.describe`-style labels ``field[target]`` and
            ``observation_noise``; values are the factors / offsets / std in force.
        """
        values = {f"{c.field}[{c.target}]": _draw(c.value, rng) for c in self.changes}
        values["observation_noise"] = _draw(self.observation_noise, rng)
        return values

    def describe(self) -> list[str]:
        """Human-readable lines, one per effect."""
        lines = [c.describe() for c in self.changes]
        if self.at_step and self.changes:
            lines = [f"from step {self.at_step}: {line}" for line in lines]
        if self.action_delay:
            told = "" if self.delay_announced else ", not announced"
            lines.append(f"action delay {self.action_delay} step(s){told}")
        if self.action_range != 1.0:
            lines.append(f"actuator range x{self.action_range:g}")
        if self.action_slew is not None:
            lines.append(f"actuator slew <= {self.action_slew:g} of the range per step")
        if isinstance(self.observation_noise, Range) or self.observation_noise:
            lines.append(f"observation noise std {_describe(self.observation_noise)}")
        return lines or ["nominal (no change)"]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for metadata and ``--json``)."""
        return {
            "name": self.name,
            "env": self.env,
            "description": self.description,
            "effects": self.describe(),
            "source": str(self.source) if self.source else None,
        }


# -- loading and validation ---------------------------------------------------------------


def _fail(where: str, key: str, expected: str, got: Any) -> ScenarioError:
    return ScenarioError(f"{where}: {key}: expected {expected}, got {got!r}")


def _number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _parse_value(where: str, key: str, raw: Any, positive: bool, dist: Any = "uniform") -> Value:
    sign = "positive " if positive else ""
    if dist not in ("uniform", "loguniform"):
        raise _fail(where, key, "dist = 'uniform' or 'loguniform'", dist)
    if _number(raw):
        if positive and raw <= 0:
            raise _fail(where, key, f"a {sign}number", raw)
        return float(raw)
    if isinstance(raw, list) and len(raw) == 2 and all(_number(x) for x in raw):
        low, high = float(raw[0]), float(raw[1])
        if low > high or (positive and low <= 0) or (dist == "loguniform" and low <= 0):
            raise _fail(where, key, f"a range [low, high] of {sign}numbers with low <= high", raw)
        return Range(low, high, dist)
    raise _fail(where, key, f"a {sign}number or a range [low, high]", raw)


def _parse_change(where: str, table: str, target: str, raw: Any) -> Change:
    key = f"[{table}].{target}"
    if isinstance(raw, dict):
        ops = [k for k in ("scale", "add") if k in raw]
        extra = sorted(set(raw) - {"scale", "add", "dist"})
        if len(ops) != 1 or extra:
            raise _fail(where, key, "a table with exactly one of 'scale' or 'add' (and optionally 'dist')", raw)
        op = ops[0]
        value = _parse_value(where, f"{key}.{op}", raw[op], positive=op == "scale", dist=raw.get("dist", "uniform"))
        return Change(table, target, op, value)  # type: ignore[arg-type]
    return Change(table, target, "scale", _parse_value(where, key, raw, positive=True))


def parse_scenario(data: Mapping[str, Any], where: str, default_name: str) -> Scenario:
    """Validate the parsed TOML of a scenario file.

    Parameters
    ----------
    data : mapping
        The parsed TOML document.
    where : str
        Where it came from, for error messages (a file path).
    default_name : str
        Name used when the document has no ``name`` key.

    Raises
    ------
    ScenarioError
        Naming the file, the key and what was expected.
    """
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ScenarioError(f"{where}: unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(sorted(_TOP_KEYS))}")
    for key in ("name", "env", "description"):
        if key in data and not isinstance(data[key], str):
            raise _fail(where, key, "a string", data[key])
    changes: list[Change] = []
    for table in FIELDS:
        entries = data.get(table, {})
        if not isinstance(entries, dict):
            raise _fail(where, f"[{table}]", "a table of MuJoCo name = value", entries)
        for target, raw in entries.items():
            changes.append(_parse_change(where, table, target, raw))
    at_step = data.get("at_step", 0)
    if not isinstance(at_step, int) or isinstance(at_step, bool) or at_step < 0:
        raise _fail(where, "at_step", "a whole number of control steps >= 0", at_step)
    action = data.get("action", {})
    if not isinstance(action, dict) or set(action) - {"delay", "announced", "range", "slew"}:
        raise _fail(where, "[action]", "a table with the keys 'delay', 'announced', 'range', 'slew'", action)
    delay = action.get("delay", 0)
    if not isinstance(delay, int) or isinstance(delay, bool) or not 0 <= delay <= MAX_DELAY:
        raise _fail(where, "[action].delay", f"an integer number of steps in [0, {MAX_DELAY}]", delay)
    announced = action.get("announced", True)
    if not isinstance(announced, bool):
        raise _fail(where, "[action].announced", "true or false", announced)
    action_range = action.get("range", 1.0)
    if not _number(action_range) or not 0 < action_range <= 1:
        raise _fail(where, "[action].range", "a share of the actuator range in (0, 1]", action_range)
    slew = action.get("slew")
    if slew is not None and (not _number(slew) or not 0 < slew <= 2):
        raise _fail(where, "[action].slew", "a share of the actuator range per step in (0, 2]", slew)
    observation = data.get("observation", {})
    if not isinstance(observation, dict) or set(observation) - {"noise_std"}:
        raise _fail(where, "[observation]", "a table with the key 'noise_std'", observation)
    noise_raw = observation.get("noise_std", 0.0)
    noise = _parse_value(where, "[observation].noise_std", noise_raw, positive=False)
    if (isinstance(noise, Range) and noise.low < 0) or (not isinstance(noise, Range) and noise < 0):
        raise _fail(where, "[observation].noise_std", "a non-negative number or range", noise_raw)
    return Scenario(
        name=data.get("name", default_name),
        env=data.get("env"),
        description=data.get("description", ""),
        changes=tuple(changes),
        action_delay=delay,
        delay_announced=announced,
        action_range=float(action_range),
        action_slew=None if slew is None else float(slew),
        observation_noise=noise,
        at_step=at_step,
    )


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Load and validate one scenario file.

    Raises
    ------
    ScenarioError
        If the file is missing, is not valid TOML, or fails validation.
    """
    path = Path(path)
    if path.is_dir():
        raise ScenarioError(f"{path}: is a folder, not a scenario file")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario file ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    scenario = parse_scenario(data, str(path), path.stem)
    return Scenario(**{**scenario.__dict__, "source": path})


# -- registry -------------------------------------------------------------------------------


def scenario_dirs() -> list[Path]:
    """Folders searched for scenario files, in order.

    ``$DIMCTRL_SCENARIO_PATH`` (``os.pathsep``-separated) first, then the scenarios shipped
    with the package (:func:`dimctrl.resources.shipped_scenarios_dir`).
    """
    from dimctrl.resources import shipped_scenarios_dir

    dirs = [Path(p) for p in os.environ.get("DIMCTRL_SCENARIO_PATH", "").split(os.pathsep) if p]
    shipped = shipped_scenarios_dir()
    if shipped is not None:
        dirs.append(shipped)
    return [d for d in dirs if d.is_dir()]


def is_shipped(scenario: Scenario) -> bool:
    """True for a scenario loaded from the files shipped with dimctrl."""
    from dimctrl.resources import shipped_scenarios_dir

    shipped = shipped_scenarios_dir()
    return shipped is not None and scenario.source is not None and scenario.source.parent == shipped


@dataclass(frozen=True)
class Registry:
    """What the search path holds: the scenarios by name, and what could not be used.

    Attributes
    ----------
    scenarios : dict
        Name -> scenario; where two files carry the same name, the one found first on the
        search path (:func:`scenario_dirs`) is used.
    shadowed : tuple of Scenario
        Scenarios hidden by an earlier one of the same name (e.g. a shipped one that a
        user's file overrides).
    broken : dict
        Files that failed to load -> their error; other scenarios stay usable.
    """

    scenarios: dict[str, Scenario]
    shadowed: tuple[Scenario, ...]
    broken: dict[Path, ScenarioError]


def scan_scenarios() -> Registry:
    """Load every file on the search path; a broken file is recorded, not raised."""
    scenarios: dict[str, Scenario] = {}
    shadowed: list[Scenario] = []
    broken: dict[Path, ScenarioError] = {}
    for d in scenario_dirs():
        for path in sorted(d.glob("*.toml")):
            if not path.is_file():
                continue
            try:
                scenario = load_scenario(path)
            except ScenarioError as exc:
                broken[path] = exc
                continue
            if scenario.name in scenarios:
                shadowed.append(scenario)
            else:
                scenarios[scenario.name] = scenario
    return Registry(scenarios, tuple(shadowed), broken)


def list_scenarios(env: str | None = None) -> list[Scenario]:
    """Every usable scenario on the search path (optionally only those written for ``env``).

    Files that fail to load are left out (:func:`scan_scenarios` reports them).
    """
    scenarios = scan_scenarios().scenarios.values()
    return [s for s in scenarios if env is None or s.env in (None, env)]


def looks_like_path(text: str) -> bool:
    """True when ``text`` is written as a file path (a ``.toml`` suffix or a folder separator)."""
    return text.endswith(".toml") or "/" in text or os.sep in text


def get_scenario(name_or_path: str | os.PathLike[str] | Scenario) -> Scenario:
    """Resolve a scenario by registry name or file path.

    A name is looked up on the search path first (a folder of that name in the working
    directory does not hide it); text with a ``.toml`` suffix or a folder separator, or
    naming an existing file and no scenario, is loaded as a file.

    Raises
    ------
    UnknownNameError
        If it is neither a known name nor an existing file; lists the known names.
    ScenarioError
        If the file (or the search-path file of that name) is malformed.
    """
    if isinstance(name_or_path, Scenario):
        return name_or_path
    text = str(name_or_path)
    if isinstance(name_or_path, os.PathLike) or looks_like_path(text):
        return load_scenario(text)
    registry = scan_scenarios()
    if text in registry.scenarios:
        return registry.scenarios[text]
    for path, error in registry.broken.items():
        if path.stem == text:
            raise error
    if Path(text).is_file():
        return load_scenario(text)
    known = ", ".join(sorted(registry.scenarios)) or "(none found)"
    skipped = f"; files that failed to load: {', '.join(map(str, registry.broken))}" if registry.broken else ""
    raise UnknownNameError(f"unknown scenario {text!r}; known scenarios: {known}{skipped}")


# -- applying to a compiled model ------------------------------------------------------------


def _names(model: mujoco.MjModel, obj: mujoco.mjtObj, count: int) -> list[str | None]:
    return [mujoco.mj_id2name(model, obj, i) for i in range(count)]


def _index(model: mujoco.MjModel, table: str) -> dict[str, list[int]]:
    """Map every addressable name of ``table``'s elements to the array rows it changes."""
    if table == "body_mass":
        names = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
        return {n: [i] for i, n in enumerate(names) if n and i > 0}  # the world body has no mass
    if table == "geom_friction":
        names = _names(model, mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)
        return {n: [i] for i, n in enumerate(names) if n}
    if table in JOINT_ARRAYS:
        index: dict[str, list[int]] = {}
        for j, n in enumerate(_names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)):
            if n:
                start = int(model.jnt_dofadr[j])
                width = {0: 6, 1: 3}.get(int(model.jnt_type[j]), 1)  # free, ball, slide/hinge
                index[n] = list(range(start, start + width))
        return index
    if table == "actuator_gear":
        index = {}
        joints = _names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
        for a, n in enumerate(_names(model, mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu)):
            if n:
                index.setdefault(n, []).append(a)
            if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT):
                joint = joints[int(model.actuator_trnid[a, 0])]
                if joint:
                    index.setdefault(joint, []).append(a)
        return index
    raise ValueError(f"unknown model table {table!r}")


def _row_name(model: mujoco.MjModel, table: str, row: int) -> str:
    """The MuJoCo name behind row ``row`` of ``table``'s array (dofs go by their joint)."""
    if table in JOINT_ARRAYS:
        obj, index = mujoco.mjtObj.mjOBJ_JOINT, int(model.dof_jntid[row])
    else:
        obj = {"body_mass": mujoco.mjtObj.mjOBJ_BODY, "geom_friction": mujoco.mjtObj.mjOBJ_GEOM}.get(
            table, mujoco.mjtObj.mjOBJ_ACTUATOR
        )
        index = row
    name = mujoco.mj_id2name(model, obj, index)
    if (
        name is None
        and obj == mujoco.mjtObj.mjOBJ_ACTUATOR
        and model.actuator_trntype[row] == mujoco.mjtTrn.mjTRN_JOINT
    ):
        joint = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[row, 0]))
        name = f"the actuator of {joint}" if joint else None
    return name or f"#{index}"


_ELEMENT = {
    "body_mass": "bodies",
    "geom_friction": "geoms",
    **dict.fromkeys(JOINT_ARRAYS, "joints"),
    "actuator_gear": "actuators (or the joints they drive)",
}


class ModelPerturber:
    """Applies a scenario's model changes to one compiled MuJoCo model.

    The nominal values of every quantity a scenario can touch are copied once at
    construction; :meth:`apply` always starts from them, so values never compound, and
    :meth:`restore` puts them back.

    Parameters
    ----------
    model, data : mujoco.MjModel, mujoco.MjData
        The compiled model to perturb and its data (needed by ``mj_setConst``).
    scenario : Scenario
        Whose changes to apply. Every name is resolved here, so an unknown MuJoCo name
        fails at construction with the list of valid names.
    env_id : str
        For error messages.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, scenario: Scenario, env_id: str = "") -> None:
        self.model, self.data, self.scenario = model, data, scenario
        self.nominal = {table: getattr(model, attr).copy() for table, attr in _MODEL_ARRAY.items()}
        self.nominal["body_inertia"] = model.body_inertia.copy()
        self._rows: list[tuple[Change, list[int]]] = []
        where = f"scenario {scenario.name!r}" + (f" ({scenario.source})" if scenario.source else "")
        for change in scenario.changes:
            index = _index(model, change.field)
            if change.target == "*":
                rows = sorted({r for rs in index.values() for r in rs})
            elif change.target in index:
                rows = index[change.target]
            else:
                valid = ", ".join(sorted(index)) or "(none)"
                raise ScenarioError(
                    f"{where}: [{change.field}] names {change.target!r}, which {env_id or 'this model'} does not "
                    f"have; valid {_ELEMENT[change.field]}: {valid}, or '*' for all"
                )
            self._rows.append((change, rows))
        self._check_ranges(where)

    def _arrays(self, values: Mapping[str, float]) -> dict[str, np.ndarray]:
        """Every perturbable array, nominal changed by ``values``."""
        arrays = {table: self.nominal[table].copy() for table in _MODEL_ARRAY}
        for change, rows in self._rows:
            v = values[f"{change.field}[{change.target}]"]
            arr = arrays[change.field]
            view = arr[:, 0] if arr.ndim == 2 else arr  # friction: sliding; gear: first component
            view[rows] = view[rows] * v if change.op == "scale" else view[rows] + v
        return arrays

    def _problems(self, arrays: Mapping[str, np.ndarray]) -> list[str]:
        """What in ``arrays`` no robot can have: a mass <= 0, a negative friction, damping,
        armature or friction loss, an actuator whose gear is zero or has changed sign (dead or reversed)."""
        first = {t: (a[:, 0] if a.ndim == 2 else a) for t, a in arrays.items()}  # the component changed
        nominal_gear = self.nominal["actuator_gear"][:, 0]
        bad = {
            "body_mass": (first["body_mass"] <= 0) & (np.arange(self.model.nbody) > 0),  # the world has no mass
            "geom_friction": first["geom_friction"] < 0,
            **{table: first[table] < 0 for table in JOINT_ARRAYS},
            "actuator_gear": (nominal_gear != 0) & (first["actuator_gear"] * nominal_gear <= 0),
        }
        what = {"body_mass": "mass <= 0", "geom_friction": "friction < 0", "joint_damping": "damping < 0",
                "joint_armature": "armature < 0", "joint_frictionloss": "friction loss < 0",
                "actuator_gear": "gear zero or reversed"}  # fmt: skip
        return [
            f"{what[table]} for {_row_name(self.model, table, int(row))!r} ({first[table][row]:g})"
            for table, rows in bad.items()
            for row in np.flatnonzero(rows)
        ]

    def _check_ranges(self, where: str) -> None:
        """Refuse a scenario whose ranges can reach an invalid model at some episode's draw.

        Every combination of range ends is tried (the changed values are monotone in each
        drawn value, so the corners bound them); constants sit at their value.
        """
        ranged = [c for c in self.scenario.changes if isinstance(c.value, Range)]
        fixed = {
            f"{c.field}[{c.target}]": float(c.value) for c in self.scenario.changes if not isinstance(c.value, Range)
        }
        if len(ranged) > 12:  # 4096 corners; beyond that check each range on its own
            corners: list[tuple[float, ...]] = []
            mids = [(c.value.low + c.value.high) / 2 for c in ranged]  # type: ignore[union-attr]
            for i, c in enumerate(ranged):
                for end in (c.value.low, c.value.high):  # type: ignore[union-attr]
                    corners.append(tuple(end if j == i else mids[j] for j in range(len(ranged))))
        else:
            corners = list(itertools.product(*((c.value.low, c.value.high) for c in ranged)))  # type: ignore[union-attr]
        for corner in corners:
            drawn = {f"{c.field}[{c.target}]": v for c, v in zip(ranged, corner, strict=True)}
            problems = self._problems(self._arrays({**fixed, **drawn}))
            if problems:
                at = ", ".join(f"{k} = {v:g}" for k, v in drawn.items())
                kind = f"draws can reach ({at})" if drawn else "values give"
                raise ScenarioError(f"{where}: its {kind} a model no robot has: {'; '.join(problems)}")

    def apply(self, values: Mapping[str, float]) -> None:
        """Set the model to nominal changed by ``values`` (from :meth:`Scenario.sample`).

        Call before ``reset``: ``mj_setConst`` (run when masses change) resets ``qpos``.
        """
        m, nom = self.model, self.nominal
        arrays = self._arrays(values)
        problems = self._problems(arrays)
        if problems:  # construction checked the ranges; this guards values passed by hand
            raise ScenarioError(f"scenario {self.scenario.name!r}: values {dict(values)} give {'; '.join(problems)}")
        for table, attr in _MODEL_ARRAY.items():
            getattr(m, attr)[:] = arrays[table]
        mass = arrays["body_mass"]
        ratio = np.divide(mass, nom["body_mass"], out=np.ones_like(mass), where=nom["body_mass"] > 0)
        m.body_inertia[:] = nom["body_inertia"] * ratio[:, None]
        mujoco.mj_setConst(m, self.data)

    def restore(self) -> None:
        """Put every nominal value back."""
        m, nom = self.model, self.nominal
        for table, attr in _MODEL_ARRAY.items():
            getattr(m, attr)[:] = nom[table]
        m.body_inertia[:] = nom["body_inertia"]
        mujoco.mj_setConst(m, self.data)

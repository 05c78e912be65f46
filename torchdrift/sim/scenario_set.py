"""Scenario sets: grids and tables of scenarios, run as batches.

A :class:`ScenarioSet` is a base configuration (a TOML mapping) and one override per
scenario, keyed by the dotted names of the TOML config (``mu``, ``track.r_min``,
``force_plant.vehicle.m``, ``protocol.initial_speed``, ...). It comes from

* a grid file (:meth:`ScenarioSet.from_grid_file`): the Cartesian product of listed
  values, e.g. ``mu = [1.0, 0.9]`` and ``"track.r_min" = [20.0, 30.0]`` (or the same
  keys in nested tables), or
* a CSV file (:meth:`ScenarioSet.from_csv`): one row a scenario, the dotted names as
  columns, each cell a TOML value (an empty cell keeps the base value).

:meth:`ScenarioSet.batches` groups the scenarios into batches that may run together
(:data:`~torchdrift.sim.scenarios.SCENARIO_KEYS` may differ within one; any other
setting that differs splits the set), each at most ``max_batch`` scenarios.
"""

from __future__ import annotations

import copy
import csv
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchdrift.config import read_toml, tomllib
from torchdrift.errors import ConfigError
from torchdrift.sim.scenarios import ExperimentConfig, ScenarioBatch, shared_settings


def _set_dotted(data: dict, dotted: str, value: Any) -> None:
    """``data[a][b][c] = value`` for ``dotted = "a.b.c"`` (creating tables on the way)."""
    *path, leaf = dotted.split(".")
    node = data
    for key in path:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ConfigError(f"'{dotted}': '{key}' is a setting, not a section")
        node = child
    node[leaf] = value


def _grid_axes(grid: Mapping, prefix: str = "") -> dict[str, list]:
    """``{dotted key: values}`` of a grid mapping (nested tables flattened)."""
    axes: dict[str, list] = {}
    for key, value in grid.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            axes.update(_grid_axes(value, f"{dotted}."))
        elif not isinstance(value, list):
            raise ConfigError(f"grid key '{dotted}' must list its values, e.g. "
                              f"{dotted} = [{value!r}], got {value!r}")
        elif not value:
            raise ConfigError(f"grid key '{dotted}' has an empty list of values")
        else:
            axes[dotted] = value
    return axes


def _cell_value(text: str) -> Any:
    """A CSV cell as a TOML value (number, bool, list, quoted string) or the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


@dataclass(frozen=True)
class ScenarioSet:
    """Scenarios as overrides of one base configuration.

    Attributes:
        base: The TOML mapping of the fixed settings (``--config``); its ``mu`` may list
            several frictions only when no override sets ``mu``.
        overrides: Per scenario ``{dotted key: value}``.
    """

    base: Mapping[str, Any]
    overrides: tuple[Mapping[str, Any], ...]

    def __post_init__(self):
        if not self.overrides:
            raise ConfigError("a scenario set needs at least one scenario")

    @classmethod
    def from_grid(cls, grid: Mapping, base: Mapping | None = None) -> ScenarioSet:
        """The Cartesian product of the grid's values (the last key varies fastest)."""
        axes = _grid_axes(grid)
        if not axes:
            raise ConfigError("the grid lists no settings")
        keys = list(axes)
        overrides = tuple(dict(zip(keys, combo)) for combo in itertools.product(*axes.values()))
        return cls._with_base_frictions(dict(base or {}), overrides)

    @classmethod
    def from_config(cls, base: Mapping) -> ScenarioSet:
        """One scenario per friction of the config mapping's ``mu`` (default 1.0)."""
        return cls._with_base_frictions(dict(base), ({},))

    @classmethod
    def from_grid_file(cls, path: str | Path, base: Mapping | None = None) -> ScenarioSet:
        """:meth:`from_grid` of a TOML file."""
        return cls.from_grid(read_toml(path), base)

    @classmethod
    def from_csv(cls, path: str | Path, base: Mapping | None = None) -> ScenarioSet:
        """One scenario per row of a CSV file with dotted names as its header."""
        path = Path(path)
        try:
            with path.open(newline="") as fh:
                rows = list(csv.DictReader(fh))
        except FileNotFoundError as exc:
            raise ConfigError(f"scenario file not found: {path}") from exc
        if not rows:
            raise ConfigError(f"scenario file {path} has no rows")
        overrides = []
        for i, row in enumerate(rows):
            if None in row:
                raise ConfigError(f"{path}: row {i + 2} has more cells than the header")
            overrides.append({k.strip(): _cell_value(v.strip()) for k, v in row.items()
                              if v is not None and v.strip()})
        return cls._with_base_frictions(dict(base or {}), tuple(overrides))

    @classmethod
    def _with_base_frictions(cls, base: dict, overrides: tuple[dict, ...]) -> ScenarioSet:
        """Scenarios without their own ``mu`` take each of the base's frictions in turn."""
        frictions = base.pop("mu", [1.0])
        frictions = frictions if isinstance(frictions, list | tuple) else [frictions]
        expanded = []
        for o in overrides:
            expanded += [o] if "mu" in o else [{"mu": m, **o} for m in frictions]
        return cls(base, tuple(expanded))

    def __len__(self) -> int:
        return len(self.overrides)

    def config(self, index: int) -> ExperimentConfig:
        """Scenario ``index``'s configuration.

        Raises:
            ConfigError: An unknown key or an impossible value (naming the scenario).
        """
        data = copy.deepcopy(dict(self.base))
        override = self.overrides[index]
        for key, value in override.items():
            _set_dotted(data, key, value)
        mu = data.get("mu")
        if isinstance(mu, list | tuple) and len(mu) != 1:
            raise ConfigError(f"scenario {index}: mu must be one friction, got {mu!r}")
        try:
            return ExperimentConfig.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"scenario {index} ({describe(override)}): {exc}") from exc

    def configs(self) -> list[ExperimentConfig]:
        return [self.config(i) for i in range(len(self))]

    def batches(self, max_batch: int | None = None) -> list[tuple[list[int], ScenarioBatch]]:
        """``[(scenario indices, batch)]``: scenarios that share every batch-level setting,
        split into as few batches of at most ``max_batch`` scenarios as hold them, dealt
        round-robin in their order (batch ``j`` of ``n``: members ``j, j + n, ...``): a
        grid's neighbours differ in one value, so every batch gets a share of each part of
        the set and batches run by parallel workers cost alike (contiguous slices of a
        friction-major grid put the slow frictions into one worker). A scenario's laps do
        not depend on its batch (to the bit)."""
        if max_batch is not None and max_batch < 1:
            raise ConfigError(f"max_batch must be >= 1, got {max_batch}")
        configs = self.configs()
        groups: dict[tuple, list[int]] = {}
        for i, c in enumerate(configs):
            groups.setdefault(shared_settings(c), []).append(i)
        out = []
        for members in groups.values():
            count = math.ceil(len(members) / (max_batch or len(members)))
            for j in range(count):
                chunk = members[j::count]
                out.append((chunk, ScenarioBatch(tuple(configs[i] for i in chunk),
                                                 tuple(self.parameters(i) for i in chunk))))
        return out

    def parameters(self, index: int) -> dict[str, Any]:
        """What sets scenario ``index`` apart: its overrides (``mu`` always)."""
        return dict(self.overrides[index])

    def keys(self) -> list[str]:
        """Every dotted key that some scenario overrides (``mu`` first)."""
        keys = dict.fromkeys(["mu"])
        for o in self.overrides:
            keys.update(dict.fromkeys(o))
        return list(keys)


def describe(override: Mapping[str, Any]) -> str:
    """A scenario's overrides on one line, ``key = value, ...``, long values shortened
    (:func:`short_value`)."""
    return ", ".join(f"{k} = {short_value(v)}" for k, v in override.items())


def short_value(value: Any) -> str:
    """A parameter's value for a line or a figure's label: a float as ``%g``, a list of
    points (a track's waypoints) as their number, anything longer than 30 characters cut
    (the full value stays in ``laps.csv`` and ``set.json``)."""
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:g}"
    if isinstance(value, list | tuple) and value and all(
            isinstance(p, list | tuple) for p in value):
        return f"{len(value)} points"
    text = repr(value)
    return text if len(text) <= 30 else text[:27] + "..."

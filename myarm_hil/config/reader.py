"""Reading the TOML files: the checked table reader, the shipped files and the default paths.

A loader walks a file's tables with :class:`Table`: every value is checked where it is read, and
every problem raises :class:`~myarm_hil.errors.ConfigError` naming the file, the dotted key, the
value and what is allowed. A key no loader read is an error too (:meth:`Table.finish`): a typo
must not silently fall back to a default. Defaults are the dataclasses' field defaults
(:func:`field_defaults`); a key the file leaves out gets the field's default as it stands, in SI.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.lie import Array, rpy_to_R

# The shipped files live inside the package, so an installed wheel finds its defaults from any
# directory; the checkout's config/ is a link to the same folder (one copy of each file).
DATA_DIR = Path(str(importlib.resources.files("myarm_hil") / "data"))
DEFAULT_ROBOT = DATA_DIR / "robot-report.toml"
DEFAULT_SCENE = DATA_DIR / "scene.toml"
DEFAULT_SUPERVISOR = DATA_DIR / "supervisor.toml"


def shipped_files() -> list[Path]:
    """The example files that ship with the package (robots, scenes, supervisor, Zenoh, systemd)."""
    return sorted(p for p in DATA_DIR.iterdir() if p.is_file())


def field_defaults(cls: type) -> dict[str, Any]:
    """The default of each field of the dataclass ``cls`` that has one (a factory is called), by
    field name: the one place a loader takes a default from."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


@dataclass(frozen=True)
class Num:
    """A number key: its bounds in the file's unit (``lo_open``: ``lo`` itself excluded) and the
    unit its message names. A key in ``"deg"`` loads as radians."""

    key: str
    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    unit: str = ""


_MISSING = object()


class Table:
    """A TOML table being read: tracks the file and the dotted key for error messages.

    Each reader method takes the key's default (None: the key is required) and returns the
    default unchanged where the file leaves the key out.
    """

    def __init__(self, file: str, data: dict[str, Any], prefix: str = "") -> None:
        self.file = file
        self.data = data
        self.prefix = prefix
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def fail(self, name: str, value: object, allowed: str) -> ConfigError:
        return ConfigError(self.file, self.key(name), value, allowed)

    def absent(self, name: str) -> bool:
        """True (and the key counts as read) when the file leaves ``name`` out."""
        self.used.add(name)
        return name not in self.data

    def raw(self, name: str, default: object = _MISSING) -> Any:
        """The value as written; ConfigError if it is missing and ``default`` is not given."""
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            raise ConfigError(self.file, self.key(name), "<missing>", "this key is required")
        return default

    def table(self, name: str, *, required: bool = True) -> Table:
        value = self.raw(name, _MISSING if required else {})
        if not isinstance(value, dict):
            raise self.fail(name, value, "must be a table")
        return Table(self.file, value, f"{self.key(name)}.")

    def sub(self, name: str, index: int, item: object, allowed: str) -> Table:
        """The table ``item``, element ``index`` of the list ``name``; ``allowed`` if it is not one."""
        if not isinstance(item, dict):
            raise self.fail(f"{name}[{index}]", item, allowed)
        return Table(self.file, item, f"{self.key(name)}[{index}].")

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        lo: float = -math.inf,
        hi: float = math.inf,
        lo_open: bool = False,
        unit: str = "",
    ) -> float:
        if default is not None and self.absent(name):
            return float(default)
        return check_number(self, name, self.raw(name), lo, hi, lo_open, unit)

    def num(self, spec: Num, default: float | None = None) -> float:
        """The key ``spec`` describes, SI (a ``"deg"`` key in radians, its default already so)."""
        if spec.unit == "deg":
            if default is not None and self.absent(spec.key):
                return float(default)
            return math.radians(
                self.number(spec.key, lo=spec.lo, hi=spec.hi, lo_open=spec.lo_open, unit="deg")
            )
        return self.number(spec.key, default, lo=spec.lo, hi=spec.hi, lo_open=spec.lo_open, unit=spec.unit)

    def nums(self, specs: Mapping[str, Num], defaults: Mapping[str, Any]) -> dict[str, float]:
        """Each of ``specs`` (by field name) read with that field's default, by field name."""
        return {f: self.num(spec, defaults.get(f)) for f, spec in specs.items()}

    def whole(self, spec: Num, default: int | None, allowed: str) -> int:
        """A whole number within ``spec``; ``allowed`` says so when it has a fraction."""
        x = self.num(spec, default)
        if x != int(x):
            raise self.fail(spec.key, x, allowed)
        return int(x)

    def vector(self, name: str, n: int, default: Sequence[float] | Array | None = None) -> Array:
        if default is not None and self.absent(name):
            return np.array(default, dtype=np.float64)
        value = self.raw(name)
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(name, value, f"must be a list of {n} numbers")
        for i, x in enumerate(value):
            check_number(self, f"{name}[{i}]", x, -math.inf, math.inf, False, "")
        return np.array(value, dtype=np.float64)

    def rotation(self, name: str, default: Array | None = None) -> Array:
        """A rotation written as roll, pitch, yaw [deg]: its 3×3 matrix."""
        if default is not None and self.absent(name):
            return np.array(default, dtype=np.float64)
        return rpy_to_R(*np.radians(self.vector(name, 3)))

    def string(self, name: str, default: str | None = None, *, choices: tuple[str, ...]) -> str:
        value = self.raw(name, _MISSING if default is None else default)
        if value not in choices:
            raise self.fail(name, value, "must be one of " + ", ".join(repr(c) for c in choices))
        return str(value)

    def auto_or_number(self, spec: Num, default: float | None) -> float | None:
        """``"auto"`` (None) or a number within ``spec``; ``default`` where the key is left out."""
        if self.absent(spec.key):
            return default
        value = self.raw(spec.key)
        if value == "auto":
            return None
        if isinstance(value, str):
            raise self.fail(
                spec.key, value, f'must be "auto" or a number in [{spec.lo}, {spec.hi}] {spec.unit}'
            )
        return check_number(self, spec.key, value, spec.lo, spec.hi, False, spec.unit)

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.fail(extra[0], self.data[extra[0]], "unknown key (check its spelling)")


def check_number(t: Table, name: str, value: object, lo: float, hi: float, lo_open: bool, unit: str) -> float:
    """``value`` as a float if it is a finite number in [lo, hi] (``(lo, hi]`` if ``lo_open``);
    ConfigError on ``t``'s key ``name`` otherwise."""
    rng = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
    allowed = f"must be a finite number in {rng}{' ' + unit if unit else ''}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise t.fail(name, value, allowed)
    x = float(value)
    if not math.isfinite(x) or x < lo or x > hi or (lo_open and x <= lo):
        raise t.fail(name, value, allowed)
    return x


def read_toml(path: str | Path, what: str) -> tuple[str, Table]:
    """The file at ``path`` (a ``what`` file: robot, scene, ...) as its name and its top table.

    Raises ConfigError if the file is missing, unreadable or not valid TOML.
    """
    p = Path(path)
    name = str(p)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            name,
            "<file>",
            name,
            f"no such {what} file (give an existing path; `myarm-hil files` lists the shipped ones)",
        ) from None
    except OSError as exc:
        raise ConfigError(name, "<file>", name, f"the {what} file cannot be read ({exc.strerror})") from None
    try:
        return name, Table(name, tomllib.loads(text))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(name, "<syntax>", str(exc), "the file is not valid TOML") from None

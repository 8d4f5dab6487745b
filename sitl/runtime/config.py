"""Strict reading of TOML data files: every error names the file, the key and the value.

A :class:`Section` wraps one TOML table. Reading a key marks it used; ``close()``
rejects the keys nobody read, so a misspelt key is an error rather than a silent
default.
"""

import math
import tomllib
from pathlib import Path


class ConfigError(ValueError):
    """A data file is wrong. The message names the file, the key and the value."""

    def __init__(self, file, key, value, problem):
        self.file, self.key, self.value, self.problem = str(file), key, value, problem
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        super().__init__(f"{file}: {key} = {shown}: {problem}")


_MISSING = object()


def load_toml(path):
    """Parse a TOML file; syntax and encoding errors become ConfigError naming the file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(path, "(file)", str(path), "no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "(syntax)", str(path), f"not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(path, "(encoding)", str(path), f"not UTF-8 text: {e}") from None


class Section:
    """One TOML table of ``file`` at dotted ``prefix``, read key by key."""

    def __init__(self, data, file, prefix=""):
        if not isinstance(data, dict):
            raise ConfigError(file, prefix or "(top)", data, "expected a table")
        self.data, self.file, self.prefix = data, file, prefix
        self.used = set()

    def key(self, name):
        """Dotted name of a key in this section, for messages."""
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name, value, problem):
        return ConfigError(self.file, self.key(name), value, problem)

    def has(self, name):
        return name in self.data

    def raw(self, name, default=_MISSING):
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, None, "missing required key")
            return default
        self.used.add(name)
        return self.data[name]

    def number(self, name, default=_MISSING, lo=None, hi=None, lo_open=False):
        """A finite float, optionally within [lo, hi] (lo exclusive with lo_open)."""
        value = self.raw(name, default)
        return self._check_number(name, value, lo, hi, lo_open)

    def _check_number(self, name, value, lo, hi, lo_open):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(name, value, "expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(name, value, "must be finite")
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise self.error(name, value, f"must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and value > hi:
            raise self.error(name, value, f"must be <= {hi}")
        return value

    def integer(self, name, default=_MISSING, lo=None, hi=None):
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, value, "expected an integer")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(name, value, f"must be in [{lo}, {hi}]")
        return value

    def vector(self, name, length, default=_MISSING):
        """A list of ``length`` finite numbers, as a tuple of floats."""
        value = self.raw(name, default)
        if not isinstance(value, list | tuple) or len(value) != length:
            raise self.error(name, value, f"expected a list of {length} numbers")
        return tuple(self._check_number(name, v, None, None, False) for v in value)

    def choice(self, name, choices, default=_MISSING):
        """A string that is one of ``choices`` (a dict or sequence); returns the string."""
        value = self.raw(name, default)
        if value not in choices:
            raise self.error(name, value, f"expected one of {', '.join(map(str, choices))}")
        return value

    def string(self, name, default=_MISSING):
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, value, "expected a string")
        return value

    def boolean(self, name, default=_MISSING):
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, value, "expected true or false")
        return value

    def section(self, name, default=_MISSING):
        """A sub-table as a Section (an empty one when missing and a default is given)."""
        value = self.raw(name, default)
        if value is None:
            value = {}
        return Section(value, self.file, self.key(name))

    def sections(self, name):
        """An array of tables as a list of Sections (empty when the key is missing)."""
        value = self.raw(name, [])
        if not isinstance(value, list):
            raise self.error(name, value, "expected an array of tables")
        return [Section(v, self.file, f"{self.key(name)}[{i}]") for i, v in enumerate(value)]

    def exclusive(self, *names):
        """The one of ``names`` present; an error when none or several are."""
        present = [n for n in names if n in self.data]
        if len(present) != 1:
            raise self.error("|".join(names), present, f"give exactly one of {', '.join(names)}")
        return present[0]

    def close(self):
        """Reject keys that were never read."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(unknown[0], self.data[unknown[0]], "unknown key")


def set_key(data, dotted, value, file):
    """Set ``dotted`` (``a.b.c``; ``a.b[1]`` for an element of a vector; every table of
    an array of tables such as ``vehicle.initial.yaw_deg``) in the parsed TOML ``data``
    to ``value``, making missing tables. Raises ConfigError naming file, key and value
    when the path runs through something that is not a table or a vector."""
    *path, last = dotted.split(".")
    index = None
    if last.endswith("]") and "[" in last:
        last, _, tail = last.partition("[")
        try:
            index = int(tail[:-1])
        except ValueError:
            raise ConfigError(file, dotted, value, "expected key[integer]") from None
    tables = [data]
    for part in path:
        nxt = []
        for t in tables:
            child = t.setdefault(part, {})
            nxt.extend(child if isinstance(child, list) else [child])
        if not nxt or not all(isinstance(t, dict) for t in nxt):
            raise ConfigError(file, dotted, value, f"{part!r} is not a table")
        tables = nxt
    for t in tables:
        if index is None:
            t[last] = value
            continue
        vec = t.get(last)
        if not isinstance(vec, list) or not 0 <= index < len(vec):
            raise ConfigError(file, dotted, value, f"{last!r} has no element {index}")
        vec[index] = value

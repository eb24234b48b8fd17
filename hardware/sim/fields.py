"""Reading nested TOML tables with errors that name the offending field.

A :class:`Fields` wraps one table and its dotted path (``samples[1].radius_mm``), so
every error a scene or material file can produce says exactly where it is.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from hardware.errors import SceneError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised only on Python 3.10
    import tomli as tomllib  # pyright: ignore[reportMissingImports]


def load_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file, turning syntax errors into a ``SceneError`` naming the file."""
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise SceneError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a folder, not a TOML file") from None
    except PermissionError:
        raise SceneError(f"{path}: cannot read it (permission denied)") from None
    except UnicodeDecodeError as error:
        raise SceneError(f"{path}: not a text file (byte {error.start} is not UTF-8)") from None
    except tomllib.TOMLDecodeError as error:
        raise SceneError(f"{path}: not valid TOML: {error}") from None


class Fields:
    """A TOML table plus the path used in error messages; reads and checks its keys."""

    def __init__(self, table: Mapping[str, Any], path: str, *, source: str = "") -> None:
        if not isinstance(table, Mapping):
            raise SceneError(f"{source}{path}: expected a table, got {type(table).__name__}")
        self._table = table
        self._path = path
        self._source = source
        self._used: set[str] = set()

    def where(self, key: str | None = None) -> str:
        """The dotted path of this table (or of one of its keys) for messages."""
        if key is None:
            return f"{self._source}{self._path}"
        return f"{self._source}{self._path}.{key}" if self._path else f"{self._source}{key}"

    def error(self, key: str, message: str) -> SceneError:
        """A ``SceneError`` about ``key`` in this table."""
        return SceneError(f"{self.where(key)}: {message}")

    def has(self, key: str) -> bool:
        """Whether ``key`` is present."""
        return key in self._table

    def peek(self, key: str) -> Any:
        """The value of ``key`` as the file has it, unchecked (None if absent)."""
        return self._table.get(key)

    def raw(self, key: str) -> Any:
        """The value of ``key`` as the file has it (None if absent), marked as read: for a
        field that may take more than one type, checked by the caller."""
        self._used.add(key)
        return self._table.get(key)

    def _get(self, key: str, default: Any) -> Any:
        self._used.add(key)
        if key in self._table:
            return self._table[key]
        if default is _REQUIRED:
            raise self.error(key, "required field is missing")
        return default

    def str(self, key: str, default: Any = None, *, choices: Sequence[str] | None = None) -> Any:
        """A string; ``choices`` restricts it."""
        value = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)} (got {value!r})")
        return value

    def optional_str(self, key: str) -> str | None:
        """A string or ``None`` when absent."""
        if key not in self._table:
            self._used.add(key)
            return None
        return self.str(key)

    def float(
        self,
        key: str,
        default: float | None = None,
        *,
        minimum: float | None = None,
        maximum: float | None = None,
        positive: bool = False,
    ) -> float:
        """A number (int or float in the file) with optional bounds."""
        value = self._get(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"expected a number, got {value!r}")
        number = float(value)
        if not math.isfinite(number):
            raise self.error(key, f"must be a finite number (got {number})")
        below = (positive and not number > 0) or (minimum is not None and number < minimum)
        above = maximum is not None and number > maximum
        if below or above:
            raise self.error(
                key, f"must be {_range_text(minimum, maximum, positive)} (got {number:g})"
            )
        return number

    def int(
        self,
        key: str,
        default: int | None = None,
        *,
        minimum: int | None = None,
        maximum: int | None = None,
    ) -> int:
        """An integer with optional bounds."""
        value = self._get(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"must be >= {minimum} (got {value})")
        if maximum is not None and value > maximum:
            raise self.error(key, f"must be <= {maximum} (got {value})")
        return value

    def bool(self, key: str, default: bool) -> bool:
        """A boolean."""
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {value!r}")
        return value

    def floats(
        self,
        key: str,
        default: Sequence[float] | None = None,
        *,
        length: int | None = None,
        min_length: int = 0,
        positive: bool = False,
        maximum: float | None = None,
    ) -> tuple[float, ...]:
        """A list of finite numbers with an exact or minimum length (and an upper bound)."""
        value = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(value, (list, tuple)):
            raise self.error(key, f"expected a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise self.error(key, f"expected {length} numbers, got {len(value)}")
        if len(value) < min_length:
            raise self.error(key, f"expected at least {min_length} numbers, got {len(value)}")
        numbers: list[float] = []
        for index, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise self.error(f"{key}[{index}]", f"expected a number, got {item!r}")
            if not math.isfinite(item):
                raise self.error(f"{key}[{index}]", f"must be a finite number (got {item})")
            if positive and not item > 0:
                raise self.error(f"{key}[{index}]", f"must be > 0 (got {item:g})")
            if maximum is not None and item > maximum:
                raise self.error(f"{key}[{index}]", f"must be <= {maximum:g} (got {item:g})")
            numbers.append(float(item))
        return tuple(numbers)

    def points(self, key: str, *, dims: int, min_count: int) -> tuple[tuple[float, ...], ...]:
        """A list of ``dims``-vectors, e.g. polygon vertices ``[[x, y], ...]`` in mm."""
        value = self._get(key, _REQUIRED)
        if not isinstance(value, list):
            raise self.error(key, f"expected a list of [{'x, y' if dims == 2 else 'x, y, z'}]")
        if len(value) < min_count:
            raise self.error(key, f"expected at least {min_count} points, got {len(value)}")
        out: list[tuple[float, ...]] = []
        for index, item in enumerate(value):
            if (
                not isinstance(item, list)
                or len(item) != dims
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in item)
            ):
                raise self.error(f"{key}[{index}]", f"expected {dims} numbers, got {item!r}")
            if not all(math.isfinite(v) for v in item):
                raise self.error(f"{key}[{index}]", f"must be finite numbers (got {item!r})")
            out.append(tuple(float(v) for v in item))
        return tuple(out)

    def table(self, key: str, *, required: bool = True) -> Fields | None:
        """A sub-table; ``None`` when absent and not required."""
        if key not in self._table:
            self._used.add(key)
            if required:
                raise self.error(key, "required table is missing")
            return None
        value = self._get(key, _REQUIRED)
        return Fields(value, self.where(key).removeprefix(self._source), source=self._source)

    def tables(self, key: str, *, min_count: int = 0) -> Iterator[Fields]:
        """An array of tables (``[[samples]]``), each with an indexed path."""
        value = self._get(key, [] if min_count == 0 else _REQUIRED)
        if not isinstance(value, list):
            raise self.error(key, "expected an array of tables")
        if len(value) < min_count:
            raise self.error(key, f"expected at least {min_count} entries, got {len(value)}")
        base = self.where(key).removeprefix(self._source)
        for index, item in enumerate(value):
            yield Fields(item, f"{base}[{index}]", source=self._source)

    def keys(self) -> list[str]:
        """All keys present in the table."""
        return list(self._table)

    def reject_unknown(self) -> None:
        """Raise on keys that were never read: a typo must not pass silently."""
        unknown = [key for key in self._table if key not in self._used]
        if unknown:
            raise self.error(unknown[0], "unknown field (check the spelling against the schema)")


_REQUIRED: Any = object()


def _range_text(minimum: float | None, maximum: float | None, positive: bool) -> str:
    """The accepted range in words: ``in 1 to 2``, ``> 0 and <= 5``, ``>= 0``, ``<= 0``."""
    if positive and (minimum is None or minimum <= 0):
        low = "> 0"
    elif minimum is not None:
        low = f">= {minimum:g}"
    else:
        return f"<= {maximum:g}"
    if maximum is None:
        return low
    return f"in {minimum:g} to {maximum:g}" if low.startswith(">=") else f"{low} and <= {maximum:g}"

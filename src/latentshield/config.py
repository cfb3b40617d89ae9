"""One base for the library's configurations: field validators, each field's constraint
declared once, the JSON round trip, a checked `replace` and presets by name.

A config is a frozen dataclass deriving from `Config`, every field declared with
``checked(default, check)``, e.g. ``steps: int = checked(1000, POSITIVE_INT)``. Building one
checks every field in order, then `Config._cross_check` (constraints between fields): a bad value
is refused when the config is built, with a `ValueError` naming the field and the value, or a
`ConfigTypeError` (a `TypeError` and a `ValueError`) for a wrong type (the text "False" for a
bool, a float for a count). `to_dict` writes the fields in order, tuples as lists; `from_dict`
refuses unknown keys and gives missing ones their defaults (records written before a field
existed still load); `replace` refuses unknown field names and checks the result;
`preset_named(name)` calls the classmethod `name`, one of `PRESETS`. A config that composes
another declares a field ``overrides_of(OtherConfig)``: a mapping of the other's field names to
values, checked by the other's declared checks when the composing config is built.

Imports nothing from the rest of the package (numpy only, for its bools).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Iterable, Mapping
from typing import Any, ClassVar, Self

import numpy as np

_CHECK = "latentshield.config.check"


class ConfigTypeError(TypeError, ValueError):
    """A config value of the wrong type (text for a number or a bool, a float for a count, …) or
    an unknown field name. A `TypeError`, and a `ValueError` like every other refused value, so
    callers catching either still do."""


class _WrongType(Exception):
    """Raised by a check's test: the value's type is wrong."""


class _Refused(Exception):
    """Raised by a check's test: the value breaks the check."""


class Check:
    """The constraint of a field. ``check(name, value)`` returns the value to store (a list made
    a tuple, a numpy integer an int, …) or raises ``"<name> must be <what>, got <value>"``: a
    `ConfigTypeError` where `test(value)` raised `_WrongType`, a `ValueError` for `_Refused`; a
    `TypeError` / `ValueError` of the test's own (a validator of another module) comes out with
    the name in front. `what` may be a function (a description that needs a lazy import)."""

    def __init__(self, what: str | Callable[[], str], test: Callable[[Any], Any]) -> None:
        self._what = what
        self.test = test

    @property
    def what(self) -> str:
        return self._what() if callable(self._what) else self._what

    def __call__(self, name: str, value: Any) -> Any:
        try:
            return self.test(value)
        except _WrongType:
            raise ConfigTypeError(f"{name} must be {self.what}, got {value!r} "
                                  f"({type(value).__name__})") from None
        except _Refused:
            raise ValueError(f"{name} must be {self.what}, got {value!r}") from None
        except TypeError as err:
            raise ConfigTypeError(f"{name}: {err}") from None
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None

    def __repr__(self) -> str:
        return f"Check({self.what!r})"


# ---------------------------------------------------------------- validators
def integer(low: int | None = None, high: int | None = None, *, what: str | None = None
            ) -> Check:
    """An integer in [low, high] (None: no bound), stored as int: numpy's integers are
    accepted; a bool or a float such as 10.0 is a wrong type."""
    if what is None:
        what = (f"an integer in [{low}, {high}]" if low is not None and high is not None
                else f"an integer ≤ {high}" if high is not None
                else "an integer" if low is None
                else "a positive integer" if low == 1
                else "a non-negative integer" if low == 0 else f"an integer ≥ {low}")

    def test(value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _WrongType
        if (low is not None and value < low) or (high is not None and value > high):
            raise _Refused
        return int(value)

    return Check(what, test)


def real(low: float | None = None, high: float | None = None, *, low_open: bool = False,
         high_open: bool = False, as_float: bool = False, what: str | None = None) -> Check:
    """A finite real number (not a bool) between `low` and `high` (None: no bound), each end
    closed unless ``*_open``. Stored as given (an int stays an int, as records hold it) unless
    `as_float`; other number types as int (numpy's integers) or float (numpy's floats, …)."""
    if what is None:
        what = _interval(low, high, low_open, high_open)

    def test(value: Any) -> Any:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _WrongType
        x = float(value)
        if (not math.isfinite(x) or (low is not None and (x <= low if low_open else x < low))
                or (high is not None and (x >= high if high_open else x > high))):
            raise _Refused
        if as_float:
            return x
        if isinstance(value, int | float):
            return value
        return int(value) if isinstance(value, numbers.Integral) else x

    return Check(what, test)


def _interval(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    left, right = ("(" if low_open else "["), (")" if high_open else "]")
    if low is not None and high is not None:
        return f"a number in {left}{low:g}, {high:g}{right}"
    if low == 0:
        return f"a {'positive' if low_open else 'non-negative'} finite number"
    if low is not None:
        return f"a finite number {'>' if low_open else '≥'} {low:g}"
    if high is not None:
        return f"a finite number {'<' if high_open else '≤'} {high:g}"
    return "a finite number"


def probability(*, low_open: bool = False, high_open: bool = False) -> Check:
    """A number in [0, 1] (an end open with ``*_open``)."""
    return real(0.0, 1.0, low_open=low_open, high_open=high_open)


def _flag(value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise _WrongType
    return bool(value)


def text(*, nonempty: bool = False) -> Check:
    """A str (non-empty with `nonempty`)."""
    def test(value: Any) -> str:
        if not isinstance(value, str):
            raise _WrongType
        if nonempty and not value:
            raise _Refused
        return value

    return Check("a non-empty string" if nonempty else "a string", test)


def one_of(*choices: Any) -> Check:
    """One of `choices` (names, usually)."""
    def test(value: Any) -> Any:
        if value not in choices:
            raise _Refused
        return value

    return Check(f"one of {list(choices)}", test)


def optional(check: Check) -> Check:
    """None, or a value `check` accepts."""
    return Check(lambda: f"{check.what} or None",
                 lambda value: None if value is None else check.test(value))


def tuple_of(item: Check, *, min_len: int = 0, length: int | None = None,
             distinct: bool = False) -> Check:
    """A sequence (not text) of values `item` accepts, stored as a tuple of what it stores: of
    `length` items, or at least `min_len`; `distinct`: no value twice."""
    size = (f"a tuple of {length}" if length is not None else "a non-empty tuple" if min_len == 1
            else f"a tuple of at least {min_len}" if min_len else "a tuple")
    size += " of distinct values" if distinct else ""

    def test(value: Any) -> tuple:
        if isinstance(value, str | bytes) or not isinstance(value, Iterable):
            raise _WrongType
        items = tuple(item.test(v) for v in value)
        if (len(items) < min_len or (length is not None and len(items) != length)
                or (distinct and len(set(items)) != len(items))):
            raise _Refused
        return items

    return Check(lambda: f"{size}, each {item.what}", test)


POSITIVE_INT = integer(1)
NON_NEGATIVE_INT = integer(0)
POSITIVE_REAL = real(0.0, low_open=True)
NON_NEGATIVE_REAL = real(0.0)
#: a bool (numpy's too, stored as bool); text such as "False" or a number is a wrong type
FLAG = Check("a bool (True or False)", _flag)


def doublings(name: str, value: int, base: int, base_name: str) -> int:
    """k ≥ 1 with ``value == base · 2**k`` (the stride-2 stages of a CNN from an image side
    down to its smallest resolution); a `ValueError` naming both otherwise."""
    k = round(math.log2(value / base)) if value >= base else -1
    if k < 1 or base * 2**k != value:
        raise ValueError(f"{name} {value} must be {base_name} ({base}) times a power of two "
                         f"(e.g. 16, 32, 64, 128)")
    return k


# ---------------------------------------------------------------- declarations
def checked(default: Any, check: Check) -> Any:
    """A dataclass field with its constraint (`default` may be `dataclasses.MISSING`)."""
    return dataclasses.field(default=default, metadata={_CHECK: check})


def _field(cls: type, name: str) -> dataclasses.Field:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise AttributeError(f"{cls.__name__} has no field {name!r}")
    return fields[name]


def check_of(cls: type, name: str) -> Check:
    """The declared check of field `name` of the config class `cls`."""
    return _field(cls, name).metadata[_CHECK]


def like(cls: type, name: str, default: Any = dataclasses.MISSING) -> Any:
    """A field declared as `cls` declares its field `name` (check, and default unless given):
    for a config that passes the field on to a `cls`."""
    field = _field(cls, name)
    return checked(field.default if default is dataclasses.MISSING else default,
                   field.metadata[_CHECK])


def field_of(load: Callable[[], type], name: str) -> Check:
    """The check of field `name` of the config class ``load()``, imported when first used (for
    a config that names another module's settings without importing it up front)."""
    return Check(lambda: check_of(load(), name).what,
                 lambda value: check_of(load(), name).test(value))


class FrozenMapping(Mapping):
    """A read-only, hashable mapping (a dataclass default may be one; a dict may not)."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Any] | Iterable[tuple[str, Any]] = ()) -> None:
        self._items = dict(items)

    def __getitem__(self, key: str) -> Any:
        return self._items[key]

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(tuple(self._items.items()))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Mapping) and self._items == dict(other.items())

    def __repr__(self) -> str:
        return repr(self._items)


def overrides_of(load: Callable[[], type | tuple[type, ...]]) -> Check:
    """A mapping {field name: value} over the config class ``load()`` (or over every class of a
    tuple: names they all declare), each value checked by the field's declared check; stored as
    a read-only mapping in the first class's field order. For a config that composes another:
    its changes to a preset of the other (`DemoConfig.wm` over `RSSMConfig`), checked when it
    is built, not when the other is."""
    def classes() -> tuple[type, ...]:
        loaded = load()
        return loaded if isinstance(loaded, tuple) else (loaded,)

    def names() -> list[str]:
        first, *rest = classes()
        return [f.name for f in dataclasses.fields(first)
                if all(f.name in {g.name for g in dataclasses.fields(cls)} for cls in rest)]

    def what() -> str:
        return f"a mapping of {' / '.join(c.__name__ for c in classes())} field names to values"

    def test(value: Any) -> FrozenMapping:
        if not isinstance(value, Mapping):
            raise _WrongType
        valid = names()
        unknown = sorted(str(k) for k in value if k not in valid)
        if unknown:
            raise ConfigTypeError(f"unknown field(s) {unknown}; valid fields are "
                                  f"{sorted(valid)}")
        out = {}
        for name in (n for n in valid if n in value):
            for cls in classes():
                out[name] = check_of(cls, name)(name, value[name])
        return FrozenMapping(out)

    return Check(what, test)


def preset_of(load: Callable[[], type]) -> Check:
    """The name of one of the presets of the config class ``load()`` (imported when used)."""
    return Check(lambda: f"one of {list(load().PRESETS)}",
                 lambda value: one_of(*load().PRESETS).test(value))


class Config:
    """Base of the frozen config dataclasses (see the module docstring)."""

    #: the preset classmethods, by name (`preset_named`)
    PRESETS: ClassVar[tuple[str, ...]] = ("tiny", "quick", "paper")
    #: what the presets are of, for messages ("unknown world-model preset 'huge'")
    LABEL: ClassVar[str] = "config"
    #: fields added after runs and cache keys were recorded, each with its default (what every
    #: earlier record meant): `to_dict` leaves such a field out while it holds that value, so
    #: the records written before it stay equal to the new ones; `from_dict` fills it back in
    ADDED_LATER: ClassVar[Mapping[str, Any]] = {}

    def __post_init__(self) -> None:
        owner = type(self).__name__
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            if _CHECK not in f.metadata:
                raise TypeError(f"{owner}.{f.name} declares no check (config.checked)")
            value = f.metadata[_CHECK](f"{owner}.{f.name}", getattr(self, f.name))
            object.__setattr__(self, f.name, value)
        self._cross_check()

    def _cross_check(self) -> None:
        """The constraints between fields, after each field's own; none by default."""

    def to_dict(self) -> dict[str, Any]:
        """The fields in order, JSON-ready: tuples become lists, mappings dicts."""
        def plain(value: Any) -> Any:
            if isinstance(value, tuple):
                return list(value)
            if isinstance(value, Mapping):
                return {k: plain(v) for k, v in value.items()}
            return value

        later = self.ADDED_LATER
        return {f.name: plain(getattr(self, f.name))
                for f in dataclasses.fields(self)  # type: ignore[arg-type]
                if f.name not in later or getattr(self, f.name) != later[f.name]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        """Inverse of `to_dict`. Unknown keys are a `ConfigTypeError` naming them; missing keys
        take their defaults; every value is checked."""
        cls._refuse_unknown(data, "key")
        return cls(**data)

    def replace(self, **changes: Any) -> Self:
        """A copy with `changes`, checked again; an unknown field name is a `ConfigTypeError`."""
        self._refuse_unknown(changes, "field")
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    @classmethod
    def preset_named(cls, name: str, **overrides: Any) -> Self:
        """The preset `name` (one of `PRESETS`) with fields overridden."""
        if name not in cls.PRESETS:
            raise ValueError(f"unknown {cls.LABEL} preset {name!r}; valid presets are "
                             f"{sorted(cls.PRESETS)}")
        return getattr(cls, name)(**overrides)

    @classmethod
    def _refuse_unknown(cls, names: Any, what: str) -> None:
        valid = sorted(f.name for f in dataclasses.fields(cls))  # type: ignore[arg-type]
        unknown = sorted(set(names) - set(valid))
        if unknown:
            raise ConfigTypeError(f"unknown {cls.__name__} {what}(s) {unknown}; valid {what}s "
                                  f"are {valid}")

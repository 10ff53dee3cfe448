"""Declaring config sections: pydantic field types that say their own limits, and pydantic's errors in
those words (companion.config composes the sections the rooms declare in their settings.py).

    @section
    class TelemetryConfig:
        rate_hz: Real = num(4.0, 0.0, 50.0, lo_open=True, unit="Hz")   # "a finite number > 0 and <= 50 (Hz)"

Real, Int, Bool, Str are strict (no "1.0" or true for a number, no 1.0 for an integer); `checked` wraps a
check no declaration can say; a check raises ValueError (or ConfigError with the rest of the key path).
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BeforeValidator, ConfigDict, Field, PlainValidator, Strict
from pydantic.dataclasses import dataclass


class ConfigError(ValueError):
    """A configuration value is unusable.

    key: the dotted key path ('control.safety_tick_hz', 'ground_stations[1].url'; '' for the whole
    file); problem: what is wrong and what is allowed; file: the YAML file, when there is one.
    """

    def __init__(self, key: str, problem: str, file: str | Path | None = None):
        self.key, self.problem, self.file = key, problem, file
        where = (f"{file}: " if file is not None else "") + (f"{key}: " if key else "")
        super().__init__(where + problem)


def invalid(key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(key, f"{value!r} is invalid: must be {allowed}")


# ---------------------------------------------------------------------------------------------------
# field declarations, and the words for what each one allows

SECTION = ConfigDict(extra="forbid", allow_inf_nan=False)
section = dataclass(frozen=True, config=SECTION)
_T = TypeVar("_T")
Real, Int, Bool, Str = (Annotated[t, Strict()] for t in (float, int, bool, str))


def empty_is_default(v):
    return {} if v is None else v  # an empty YAML section means its defaults


#: A nested section: Section[CameraConfig], its default `Field(default_factory=CameraConfig)`.
Section = Annotated[_T, BeforeValidator(empty_is_default)]


def num(default: float, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, unit: str = ""):
    """A finite number in [lo, hi] ((lo, hi] with lo_open), in `unit`."""
    return Field(default, ge=None if lo_open else lo, gt=lo if lo_open else None, le=hi, description=unit)


def integer(default: int, lo: int, hi: int | None = None):
    return Field(default, ge=lo, le=hi)


def checked(fn, allowed: str) -> PlainValidator:
    """A value `fn` checks: it returns the value to keep, or None when it is not `allowed`
    (null passes when `allowed` starts with "null")."""
    def check(v):
        if v is None and allowed.startswith("null"):
            return None
        if (out := fn(v)) is None:
            raise ValueError(f"{v!r} is invalid: must be {allowed}")
        return out

    return PlainValidator(check)


def path_or_none(v):
    return v if isinstance(v, str) and v.strip() and "\0" not in v else None


OptionalPath = Annotated[str | None, checked(path_or_none, "null or a file path")]


def describe(tp, metadata=(), text: str | None = None) -> str | None:
    """What a field of type `tp` with pydantic constraints `metadata` allows, in words; `text` is a number's
    unit, or the words for any other type."""
    args = [typing.get_args(a)[0] if typing.get_origin(a) is Annotated else a for a in typing.get_args(tp)]
    if isinstance(tp, types.UnionType) and len(args) == 2 and type(None) in args:
        inner = describe(next(a for a in args if a is not type(None)), metadata, text)
        return inner if inner is None or inner.startswith("null") else inner + " or null"
    bounds = {k: getattr(m, k.lower()) for m in metadata for k in ("Ge", "Gt", "Le") if type(m).__name__ == k}
    if tp is float:
        lo = f"> {bounds['Gt']:g}" if "Gt" in bounds else f">= {bounds['Ge']:g}" if "Ge" in bounds else ""
        limits = " and ".join(w for w in (lo, f"<= {bounds['Le']:g}" if "Le" in bounds else "") if w)
        return "a finite number" + (f" {limits}" if limits else "") + (f" ({text})" if text else "")
    if tp is int:
        lo, hi = bounds.get("Ge"), bounds.get("Le")
        return "an integer" if lo is None else f"an integer >= {lo}" if hi is None else f"an integer in {lo}..{hi}"
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(typing.get_args(tp))
    if typing.get_origin(tp) is tuple and set(args) == {float}:
        return f"a list of {len(args)} finite numbers"
    if typing.get_origin(tp) is tuple and dataclasses.is_dataclass(args[0]):
        return "a list of at least one {" + ", ".join(f.name for f in dataclasses.fields(args[0])) + "}"
    return {bool: "true or false", str: text or "a string"}.get(tp, text)


def unknown_key(name: str, where: str, allowed: list[str]) -> str:
    close = difflib.get_close_matches(name, allowed, n=1)
    return (f"unknown key in {where or 'the config file'} (allowed: {', '.join(allowed)})"
            + (f"; did you mean {close[0]!r}?" if close else ""))


def _walk(root, loc: tuple) -> tuple[Any, Any]:
    """(the type of the value at `loc`, the FieldInfo declaring it); (None, None) off the declared tree."""
    cls, info = root, None
    for part in (p for p in loc if not isinstance(p, int)):
        if part not in (fields := getattr(cls, "__pydantic_fields__", {})):
            return None, None
        info = fields[part]
        args = typing.get_args(info.annotation)
        cls = args[0] if typing.get_origin(info.annotation) is tuple and args else info.annotation
    return cls, info


def _key(loc, vector: bool = True) -> str:
    """'ground_stations[1].url' from ('ground_stations', 1, 'url'); an item of a `vector` is the vector's key."""
    out = ""
    for i, part in enumerate(loc):
        if isinstance(part, str):
            out += f".{part}" if out else part
        elif i + 1 < len(loc) or not vector:
            out += f"[{part}]"
    return out


def config_error(err: dict, root) -> ConfigError:
    """One pydantic error in validating section `root` as a ConfigError naming the key path, the value and
    what is allowed."""
    loc = tuple(err["loc"])
    key, exc = _key(loc), (err.get("ctx") or {}).get("error")
    if isinstance(exc, ConfigError):  # a check's own error: its key is the rest of the path
        return ConfigError(f"{key}{'' if exc.key[:1] in ('', '[') else '.'}{exc.key}".lstrip("."), exc.problem)
    if isinstance(exc, ValueError):
        return ConfigError(key, str(exc))
    if err["type"] in ("unexpected_keyword_argument", "invalid_key"):  # a misspelt key, or one that is no string
        holder, _ = _walk(root, loc[:-1])
        allowed = list(getattr(holder, "__pydantic_fields__", ()))
        where = _key(loc[:-1], vector=False)
        return ConfigError(f"{where}.{loc[-1]}" if where else str(loc[-1]), unknown_key(str(loc[-1]), where, allowed))
    if err["type"] == "dataclass_type":  # a section (an item of a list of them too) that is not a mapping
        return ConfigError(_key(loc, vector=False), f"must be a mapping of keys to values, got {err['input']!r}")
    _, info = _walk(root, loc)
    allowed = info and describe(info.annotation, info.metadata, info.description)
    item = f" at [{loc[-1]}]" if loc and isinstance(loc[-1], int) and err["type"] != "missing" else ""
    return ConfigError(key, f"{err['input']!r}{item} is invalid: must be {allowed or err['msg'].lower()}")

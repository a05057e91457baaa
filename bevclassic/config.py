"""Strict, typed configuration: nested dataclasses built from plain mappings.

Unknown keys raise :class:`~bevclassic.errors.ConfigError` naming the key and the
closest valid one, so a typo never silently falls back to a default.

Every number given for an option is range-checked (:func:`option_range`): NaN and
infinity are never accepted, and each int/float option has an allowed range, declared
with the field (``option(1.5, gt=0)`` or ``field(metadata={"range": Range(...)})``) or
else taken from the naming convention of :data:`NAME_RULES` (lengths, sigmas, radii,
weights >= 0; fractions in [0, 1]; resolutions > 0; ints >= 0).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import numbers
import re
import typing
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

from ._io import SMALL_JSON_BYTES, DuplicateKeyError, duplicate_key_message, json_loads, load_json
from .errors import ConfigError, ConfigFileError, did_you_mean

__all__ = ["from_mapping", "to_mapping", "parse_overrides", "expand_dotted", "apply_overrides", "fields_of", "Range",
           "option", "option_range", "check_options", "NAME_RULES", "load_config_json"]


@dataclass(frozen=True)
class Range:
    """Allowed values of a numeric option: ``lo``/``hi`` bounds (None = unbounded), each
    inclusive unless ``*_open``. Every range excludes NaN and infinity."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, v) -> bool:
        try:
            if not math.isfinite(v):
                return False
        except OverflowError:  # an int too large for a float
            return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        return not (self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi))

    def __str__(self) -> str:
        if self.lo is None and self.hi is None:
            return "a finite number"
        lo = "(-inf" if self.lo is None else ("(" if self.lo_open else "[") + f"{self.lo:g}"
        hi = "inf)" if self.hi is None else f"{self.hi:g}" + (")" if self.hi_open else "]")
        return f"in {lo}, {hi}"


ANY = Range()
NON_NEGATIVE = Range(0.0)
POSITIVE = Range(0.0, lo_open=True)
UNIT = Range(0.0, 1.0)
POSITIVE_INT = Range(1.0)
#: stage options (``StageConfig.options``) are checked by the stage's own Config, which
#: knows their names and ranges
CHECKED_BY_CONSUMER = None

#: Ranges by option name for fields that declare none, first match wins (ints fall
#: back to >= 0, floats to any finite number). Names whose sign carries meaning are
#: listed first: a negative ``marking_margin_m`` / ``min_channel_area_m2`` switches
#: the retrievers' marking disc / structure test off, ``ground_z_m`` and ``ego_box_m``
#: are coordinates.
NAME_RULES: tuple[tuple[re.Pattern, Range | None], ...] = tuple((re.compile(p), r) for p, r in (
    (r"^options$", CHECKED_BY_CONSUMER),
    (r"^(ground_z_m|ego_box_m|marking_margin_m|min_channel_area_m2)$", ANY),
    (r"(^|_)(fraction|fill)$|^ratio$", UNIT),
    (r"(^|_)resolutions?$|^size_m$|^query_size_m$|^(range_)?step_m$|^stride_m$|_step_deg$"
     r"|^heading_steps_deg$|^scales$|^cell_m$|^sigma_d$|^lr$|^epsilon$", POSITIVE),
    (r"^(rotations|rotation_chunk|supersample|fine_factor|batch|batch_size|epochs|rings|n_azimuth|dim"
     r"|heads|cells|tiny_channels|windows_per_sample|peaks|max_candidates|candidates|hypotheses"
     r"|final_hypotheses|headings_per_candidate|headings_per_peak)$", POSITIVE_INT),
    (r"(_m|_m2|_px|_deg)$|sigma|radius|weight|spacing|power|_per_m$|^lambda_", NON_NEGATIVE),
))


def option(default: Any = dataclasses.MISSING, *, ge: float | None = None, gt: float | None = None,
           le: float | None = None, lt: float | None = None, **kwargs) -> Any:
    """A dataclass field with its allowed range, e.g. ``sigma_m: float = option(1.5, gt=0)``."""
    rng = Range(gt if gt is not None else ge, lt if lt is not None else le, gt is not None, lt is not None)
    return dataclasses.field(default=default, metadata={"range": rng, **kwargs.pop("metadata", {})},
                             **kwargs)


def option_range(f: dataclasses.Field, tp: Any = None) -> Range | None:
    """The allowed range of numbers in option ``f`` (its declared one, else by name and type;
    None: checked where the value is used)."""
    declared = f.metadata.get("range") if f.metadata else None
    if declared is not None:
        return declared
    for pattern, rng in NAME_RULES:
        if pattern.search(f.name):
            return rng
    return NON_NEGATIVE if tp is int else ANY


def check_options(obj, where: str = "config") -> None:
    """Range-check every numeric field of a constructed config dataclass, and check that every
    ``Literal`` field holds one of its choices (for ``__post_init__`` of configs that are also built
    directly, not only by :func:`from_mapping`, whose coercion checks the choices of a mapping's values)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if _is_numpy_scalar(value):  # held as the Python one, as from_mapping's coercion holds it (JSON writes it)
            value = value.item()
            object.__setattr__(obj, f.name, value)
        _check_plain_type(value, hints[f.name], f"{where}.{f.name}")
        if typing.get_origin(hints[f.name]) is typing.Literal and value not in typing.get_args(hints[f.name]):
            choices = ", ".join(repr(a) for a in typing.get_args(hints[f.name]))
            raise ConfigError(f"{where}.{f.name}: {value!r} is not one of {choices}")
        _check_range(value, f, hints[f.name], f"{where}.{f.name}")


def _is_numpy_scalar(value: Any) -> bool:
    """A numpy number, bool or string (np.int64(2), np.True_), without importing numpy."""
    return type(value).__module__ == "numpy" and getattr(value, "ndim", None) == 0 and hasattr(value, "item")


def _is_bool(value: Any) -> bool:
    # numpy's bool is np.bool_ (named "bool" since numpy 2), not a bool
    return isinstance(value, bool) or (_is_numpy_scalar(value) and isinstance(value.item(), bool))


def _check_plain_type(value: Any, tp: Any, where: str) -> None:
    """A field declared ``int``, ``float``, ``bool``, ``str`` or a config dataclass holds one (for a config built
    directly: :func:`from_mapping` coerces a mapping's values). ``frames=2.5`` failed at the first sample's slice,
    ``frames=True`` wrote a config.json that does not read back."""
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    elif tp is str:
        ok = isinstance(value, str)
    elif dataclasses.is_dataclass(tp) and isinstance(tp, type):
        ok = isinstance(value, tp)
    else:
        return
    if not ok:
        want = tp.__name__ if tp in (bool, int, float, str) else f"a {tp.__name__}"
        raise ConfigError(f"{where}: expected {want}, got {type(value).__name__} {value!r:.60}")


def _numbers(value: Any, where: str) -> Iterator[tuple[str, Any]]:
    """(location, number) for every int/float inside an option value (not inside nested
    configs: those check their own fields)."""
    if isinstance(value, bool) or dataclasses.is_dataclass(value):
        return
    if isinstance(value, (int, float)):
        yield where, value
    elif isinstance(value, Mapping):
        for k, v in value.items():
            yield from _numbers(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _numbers(v, f"{where}[{i}]")


def _check_range(value: Any, f: dataclasses.Field, tp: Any, where: str) -> None:
    rng = option_range(f, tp)
    if rng is CHECKED_BY_CONSUMER:
        return
    for loc, v in _numbers(value, where):
        if v not in rng:
            raise ConfigError(f"{loc}: {v!r} is out of range (allowed: {rng})")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union or (origin is not None and str(origin) == "types.UnionType"):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: {value!r} does not match {tp}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if value is None:  # `--set aligner=null`: "StageConfig.__init__() missing 1 required positional argument"
            raise ConfigError(f"{where}: expected a mapping of options, got None")
        return from_mapping(tp, value, where=where)
    if origin in (tuple, list):
        if isinstance(value, str):
            value = [v for v in value.split(",") if v != ""]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        return origin(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is dict or tp is dict:  # a bare ``dict`` annotation has no origin
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        if len(args) != 2:
            return dict(value)
        # the values are typed too: `channels={"walkway": "x"}` failed later without a key, `true` was 1.0
        return {k: _coerce(v, args[1], f"{where}.{k}") for k, v in value.items()}
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if tp is bool:
        if _is_bool(value):
            return bool(value)
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if tp is int:
        if _is_bool(value):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, numbers.Integral):  # numpy's integers too
            return int(value)
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if _is_bool(value):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if isinstance(value, numbers.Real):  # numpy's numbers too
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def fields_of(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def from_mapping(cls, data: Mapping | None, *, where: str = "config"):
    """Build dataclass ``cls`` from ``data``; unknown keys and bad types raise ConfigError."""
    if data is None:
        data = {}
    if dataclasses.is_dataclass(data) and isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of options, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = fields_of(cls)
    kwargs = {}
    for key, value in data.items():
        if key not in known:
            # an option of a nested group (the ecc aligner's correlation options): `corridor_reach_m` is
            # `correlation.corridor_reach_m` there, which the list of this level's keys did not say
            nested = [f"{k}.{key}" for k in known if isinstance(hints.get(k), type)
                      and dataclasses.is_dataclass(hints[k]) and key in fields_of(hints[k])]
            hint = did_you_mean(key, known) or (f"; did you mean '{nested[0]}'?" if nested else "")
            raise ConfigError(f"{where}: unknown key '{key}'{hint} (valid: {', '.join(sorted(known))})")
        kwargs[key] = _coerce(_merge_onto_default(known[key], value), hints[key], f"{where}.{key}")
        _check_range(kwargs[key], known[key], hints[key], f"{where}.{key}")
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as e:
        if isinstance(e, ConfigError) and str(e).startswith(where):  # it names its key already (check_options)
            raise
        raise ConfigError(f"{where}: {e}") from e
    return obj


def _merge_onto_default(f: dataclasses.Field, value: Any) -> Any:
    """A partial mapping for a nested-dataclass field is applied on top of that field's own
    default, so ``night.camera.divider=[3.5, -0.1]`` keeps the other night evidence tables
    instead of resetting them to the nested class' generic defaults."""
    if not isinstance(value, Mapping):
        return value
    if f.default_factory is not dataclasses.MISSING:
        default = f.default_factory()
    elif f.default is not dataclasses.MISSING:
        default = f.default
    else:
        return value
    if not dataclasses.is_dataclass(default) or isinstance(default, type):
        return value
    return apply_overrides(to_mapping(default), value)


def to_mapping(obj) -> Any:
    """Dataclass -> plain JSON-able mapping (recursively)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


def load_config_json(path) -> Any:
    """Parse a JSON file of settings (a preset file, a p_2m table); a missing file, malformed or too deeply
    nested JSON raise :class:`~bevclassic.errors.ConfigFileError` (an InputError and a ConfigError) naming
    the file (and the line)."""
    return load_json(path, what="settings file", error=ConfigFileError, max_bytes=SMALL_JSON_BYTES)


def _parse_value(text: str, key: str) -> Any:
    try:
        return json_loads(text)
    except DuplicateKeyError as e:  # JSON, but one whose meaning readers differ on: not the text it is
        raise ConfigError(f"override {key}: key {e.duplicate_key!r} {duplicate_key_message(e)}") from None
    except json.JSONDecodeError:
        return text
    except RecursionError:
        raise ConfigError(f"override {key}: value nested too deeply ({len(text)} characters)") from None


def parse_overrides(items: list[str] | None) -> dict:
    """``["retriever.name=pyramid", "align.scales=[1,0.5]"]`` -> nested dict.

    Values are parsed as JSON when they are valid JSON, else kept as strings.
    """
    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value")
        key, text = item.split("=", 1)
        _set_dotted(out, key.strip(), _parse_value(text, key.strip()), repr(item))
    return out


def expand_dotted(overrides: Mapping) -> dict:
    """A mapping of overrides whose keys may be dotted (``{"aligner.options.blur_m": [1, 1, 1]}``,
    the ``--set`` spelling from Python) -> the nested dict :func:`apply_overrides` merges."""
    out: dict = {}
    for key, value in overrides.items():
        if not isinstance(key, str):
            raise ConfigError(f"override keys are strings, got {key!r}")
        # a copy: a later dotted key would set its part inside the caller's own nested dict
        _set_dotted(out, key, copy.deepcopy(value), repr(key))
    return out


def _set_dotted(out: dict, key: str, value: Any, item: str) -> None:
    """Put ``value`` at dotted ``key`` of ``out`` (``item``: the override as the user wrote it)."""
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"override {item} has an empty key part")
    node = out
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {item} conflicts with an earlier one")
    last = parts[-1]
    earlier = node.get(last)
    # a later object merges into the earlier keys: `a.options.x=1 --set a.options={"y": 2}` dropped x
    # without a word; a plain value in place of earlier keys is a conflict, as the other order is
    if isinstance(earlier, dict) and isinstance(value, Mapping):
        value = apply_overrides(earlier, value)
    elif isinstance(earlier, dict) and earlier:
        raise ConfigError(f"override {item} conflicts with an earlier one (it would replace "
                          f"{key}.{sorted(earlier)[0]} ...)")
    node[last] = value


def apply_overrides(base: Mapping, overrides: Mapping) -> dict:
    """Deep-merge ``overrides`` into a copy of ``base``.

    A stage whose ``name`` the override changes starts from the override alone: the
    base's options belong to the stage it named (``--set aligner.name=orb`` on a preset
    with correlation options gives orb with its own defaults, not correlation's options).
    """
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for k, v in overrides.items():
        old = out.get(k)
        if (isinstance(v, Mapping) and isinstance(old, Mapping) and "name" in v and "name" in old
                and v["name"] != old["name"]):
            out[k] = apply_overrides({}, v)
        elif isinstance(v, Mapping) and isinstance(old, Mapping):
            out[k] = apply_overrides(out[k], v)
        else:
            out[k] = v
    return out

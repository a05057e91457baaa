"""Stages by name: built-ins register with :func:`register`, plugins via entry points.

Each registered class has a nested dataclass ``Config``; :func:`create` builds it
from a mapping and raises on unknown keys. Third-party packages add stages through
the entry-point group ``bevclassic.plugins``: each entry point is a module (or a
callable) that, when loaded, calls :func:`register`. A plugin that fails to import
is recorded with its error (:func:`plugin_errors`) and does not break the others; so is one that registers
a name another class has (a built-in's: the built-ins are registered first).
"""
from __future__ import annotations

import dataclasses
import importlib
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from .config import from_mapping, to_mapping
from .errors import ConfigError, did_you_mean

__all__ = ["KINDS", "register", "get", "create", "available", "plugin_errors", "describe",
           "load_plugins", "query_resolutions", "reads_query_raster", "map_resolutions", "option_ranges"]

KINDS = ("segmenter", "retriever", "aligner")
ENTRY_POINT_GROUP = "bevclassic.plugins"

# modules whose import registers the built-in stages of each kind
_BUILTIN_MODULES = {
    "segmenter": ("bevclassic.segmentation",),
    "retriever": ("bevclassic.retrieval", "bevclassic.learned"),
    "aligner": ("bevclassic.alignment",),
}


@dataclass(frozen=True)
class Entry:
    kind: str
    name: str
    cls: type
    source: str  # "builtin" or the entry point / module that registered it
    summary: str


_registry: dict[str, dict[str, Entry]] = {k: {} for k in KINDS}
_loaded_builtins: set[str] = set()
_plugins_loaded = False
_plugin_errors: dict[str, str] = {}


def register(kind: str, name: str, *, source: str | None = None) -> Callable[[type], type]:
    """Class decorator: make ``cls`` available as stage ``name`` of ``kind``.

    ``cls`` must define a dataclass ``Config`` and accept it as its only constructor
    argument.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown stage kind {kind!r}; expected one of {KINDS}")

    def deco(cls: type) -> type:
        cfg = getattr(cls, "Config", None)
        if cfg is None or not dataclasses.is_dataclass(cfg):
            raise TypeError(f"{cls.__name__} must define a dataclass 'Config' to be registered")
        src = source or ("builtin" if cls.__module__.startswith("bevclassic.") else cls.__module__)
        if src != "builtin":  # a user's class meets the built-ins' names however early it is registered
            _ensure_builtins(kind)
        taken = _registry[kind].get(name)
        if taken is not None and _qualified(taken.cls) != _qualified(cls):  # the same class again: a reload
            # a plugin named "pyramid" replaced the built-in silently (every preset then ran it under the
            # built-in's name), or was replaced by it, as the modules happened to be imported
            raise ValueError(f"{kind} {name!r} is taken by {_qualified(taken.cls)} ({taken.source}): register "
                             f"{_qualified(cls)} under another name")
        doc = (cls.__doc__ or "").strip().splitlines()
        _registry[kind][name] = Entry(kind, name, cls, src, doc[0] if doc else "")
        return cls

    return deco


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def _ensure_builtins(kind: str) -> None:
    for mod in _BUILTIN_MODULES[kind]:
        if mod in _loaded_builtins:
            continue
        importlib.import_module(mod)  # (a module being imported comes back from sys.modules as it is)
        _loaded_builtins.add(mod)  # after: a module whose import failed is imported again next time


def load_plugins(force: bool = False) -> dict[str, str]:
    """Load every ``bevclassic.plugins`` entry point once; return {name: error} failures."""
    global _plugins_loaded
    if _plugins_loaded and not force:
        return dict(_plugin_errors)
    _plugins_loaded = True
    from importlib.metadata import entry_points

    for kind in KINDS:  # the built-ins first, whichever kind is asked for: a plugin cannot take their names
        _ensure_builtins(kind)

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
            if callable(obj) and not isinstance(obj, type):
                obj()
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not break the others
            _plugin_errors[ep.name] = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    return dict(_plugin_errors)


def plugin_errors() -> dict[str, str]:
    load_plugins()
    return dict(_plugin_errors)


def _entries(kind: str) -> dict[str, Entry]:
    if kind not in KINDS:
        raise ConfigError(f"unknown stage kind {kind!r}; expected one of {KINDS}")
    _ensure_builtins(kind)
    load_plugins()
    return _registry[kind]


def available(kind: str) -> list[str]:
    return sorted(_entries(kind))


def get(kind: str, name: str) -> Entry:
    entries = _entries(kind)
    if name not in entries:
        raise ConfigError(f"unknown {kind} '{name}'{did_you_mean(name, entries)} (available: "
                          f"{', '.join(sorted(entries))})")
    return entries[name]


def create(kind: str, name: str, options: Mapping[str, Any] | None = None) -> Any:
    """Instantiate stage ``name`` of ``kind`` with ``options`` (unknown keys raise)."""
    from . import stages

    entry = get(kind, name)
    cfg = from_mapping(entry.cls.Config, options or {}, where=f"{kind}[{name}]")
    stage = entry.cls(cfg)
    protocol = {"segmenter": stages.Segmenter, "retriever": stages.Retriever, "aligner": stages.Aligner}[kind]
    if not isinstance(stage, protocol):  # a misnamed method failed at the first sample, after the map's index
        lacks = [m for m in ("segment", "prepare", "retrieve", "align")
                 if hasattr(protocol, m) and not callable(getattr(stage, m, None))]
        raise ConfigError(f"{kind} '{name}' ({entry.source}: {_qualified(entry.cls)}) lacks the method(s) "
                          f"{', '.join(lacks)} of the {kind} protocol (bevclassic.stages.{protocol.__name__})")
    return stage


def option_ranges(cls: type, prefix: str = "") -> dict[str, str]:
    """Allowed range of every numeric option of config dataclass ``cls``, by dotted key."""
    import typing

    from .config import option_range

    hints = typing.get_type_hints(cls)
    out: dict[str, str] = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out.update(option_ranges(tp, f"{prefix}{f.name}."))
            continue
        rng = option_range(f, tp)
        if rng is not None and any(t in str(tp) for t in ("int", "float")):
            out[prefix + f.name] = str(rng)
    return out


def describe(kind: str) -> list[dict]:
    """Name, source, summary, config fields with defaults, and the allowed range of each
    numeric option of every stage of ``kind``."""
    out = []
    for name in available(kind):
        e = _registry[kind][name]
        row = {"kind": kind, "name": name, "source": e.source, "summary": e.summary}
        try:
            row["config"] = to_mapping(e.cls.Config())
        except (TypeError, ValueError) as exc:  # one stage whose Config needs an option must not hide its kind
            row["config"], row["config_error"] = {}, f"its Config cannot be built without options ({exc})"
        out.append({**row, "ranges": option_ranges(e.cls.Config)})
    return out


def _resolution_values(obj) -> list[float]:
    out = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out += _resolution_values(v)
        elif f.name == "resolution" or f.name.endswith("_resolution"):
            out.append(float(v))
        elif f.name == "resolutions":
            out += [float(r) for r in v]
    return out


def map_resolutions(config: Mapping[str, Any]) -> tuple[float, ...]:
    """Resolutions (m/px) to which a localizer config's retriever block-averages the map (``resolution``,
    ``*_resolution``, ``resolutions`` of its options, undivided: the map is not supersampled), so each must be
    a whole multiple of a map's pixel (the aligner resamples a map of any pixel). Empty for a retriever this
    tree cannot build (its own error says why)."""
    ret = config.get("retriever") or {}
    if "name" not in ret:
        return ()
    try:
        cfg = from_mapping(get("retriever", ret["name"]).cls.Config, ret.get("options") or {},
                           where=f"retriever[{ret['name']}]")
    except ConfigError:
        return ()
    return tuple(sorted(set(_resolution_values(cfg))))


def reads_query_raster(config: Mapping[str, Any]) -> bool:
    """Whether a localizer config reads the sample's query raster as it is: its segmenter is ``query``, or
    ``auto`` (the query raster wherever a sample has one); a sensor segmenter builds its own BEV."""
    return (config.get("segmenter") or {}).get("name", "query") in ("query", "auto")


def query_resolutions(config: Mapping[str, Any]) -> tuple[float, ...]:
    """Resolutions (m/px) to which a localizer config's retriever block-averages the
    sample's query raster, so each query edge must be a whole multiple of each.

    Read from the retriever's options by the naming convention of the built-in
    retrievers (``resolution``, ``*_resolution``, ``resolutions``). Empty when the
    query raster is not used as is (a sensor segmenter builds its own BEV); ``auto``
    uses the query raster wherever a sample has one.
    """
    ret = config.get("retriever") or {}
    if not reads_query_raster(config) or "name" not in ret:
        return ()
    cfg = from_mapping(get("retriever", ret["name"]).cls.Config, ret.get("options") or {},
                       where=f"retriever[{ret['name']}]")
    # ``supersample`` (pyramid, correlation) block-averages the query to resolution / supersample
    ss = getattr(cfg, "supersample", 1)
    return tuple(sorted({r / ss for r in _resolution_values(cfg)}))

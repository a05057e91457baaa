"""Named localizer configurations: the one place presets are defined.

``bevclassic presets`` lists them; ``eval/presets/<name>.json`` mirror them for
users who prefer editing a file (``bevclassic presets --write eval/presets --overwrite``
regenerates the mirror after a preset changed here; without ``--overwrite`` a mirror file
that differs, an edited one, is kept). A preset is a plain mapping for
:class:`~bevclassic.localizer.LocalizerConfig`; ``--set key=value`` overrides
apply on top of it.
"""
from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Mapping

from .config import apply_overrides, expand_dotted, load_config_json
from .errors import ConfigError, did_you_mean

__all__ = ["DEFAULT_PRESET", "PRESETS", "DESCRIPTIONS", "preset", "resolve", "write_mirror"]

DEFAULT_PRESET = "fast"

# The fine stage of ``fast`` aligns the top cell, and the next four only when the coarse margin is
# small (a look-alike place the coarse stage cannot tell from the right one): one of those replaces
# the top cell's answer when its placement NCC is clearly higher. Aligned always, or on a wider
# margin, they lose correct answers about as often as they win them (fine_notes.md, sessions 4 and 23).
# Inside the block the correlation aligner keeps the coarse pose's own basin unless another
# hypothesis clearly wins (its ``seed_margin``).
PRESETS: dict[str, dict] = {
    "fast": {
        # the sample's query raster, else its lidar (+ cameras): bevclassic.segmentation.auto
        "segmenter": {"name": "auto", "options": {}},
        "retriever": {"name": "pyramid", "options": {}},
        "aligner": {"name": "correlation", "options": {}},
        "frames": 1, "top_k": 5, "top_k_margin": 0.035, "select": "ncc", "select_min_gain": 0.025,
    },
    "accurate": {
        "segmenter": {"name": "query", "options": {}},
        "retriever": {"name": "correlation", "options": {}},
        "aligner": {"name": "ecc", "options": {}},
        "frames": 1, "top_k": 1,
    },
    "paper-orb": {
        "segmenter": {"name": "query", "options": {}},
        "retriever": {"name": "pyramid", "options": {}},
        "aligner": {"name": "orb", "options": {}},
        "frames": 1, "top_k": 1,
    },
    "paper-sift": {
        "segmenter": {"name": "query", "options": {}},
        "retriever": {"name": "pyramid", "options": {}},
        "aligner": {"name": "sift", "options": {}},
        "frames": 1, "top_k": 1,
    },
    "learned": {
        "segmenter": {"name": "query", "options": {}},
        "retriever": {"name": "learned", "options": {}},
        "aligner": {"name": "correlation", "options": {}},
        "frames": 1, "top_k": 1,
    },
    "lidar": {
        "segmenter": {"name": "lidar", "options": {}},
        "retriever": {"name": "pyramid", "options": {}},
        "aligner": {"name": "correlation", "options": {}},
        "frames": 1, "top_k": 1,
    },
    "fusion": {
        "segmenter": {"name": "fusion", "options": {}},
        "retriever": {"name": "pyramid", "options": {}},
        "aligner": {"name": "correlation", "options": {}},
        "frames": 1, "top_k": 1,
    },
}

DESCRIPTIONS: dict[str, str] = {
    "fast": "the default: coarse-to-fine pyramid retrieval + correlation alignment that keeps the "
            "coarse pose's basin unless another clearly wins",
    "accurate": "exhaustive FFT retrieval (every heading and position of the window) + correlation then ECC "
                "refinement; 10-15x the CPU of fast and no more accurate on the held-out sets (trust_notes.md)",
    "paper-orb": "the paper's classical baseline: ORB features + RANSAC in the 3x3 block",
    "paper-sift": "the paper's classical baseline: SIFT features + RANSAC in the 3x3 block",
    "learned": "learned cross-attention retriever (needs torch) + correlation alignment",
    "lidar": "BEV built from the sample's lidar sweep, then pyramid + correlation",
    "fusion": "camera + lidar BEV (context-aware fusion), then pyramid + correlation",
}


def preset(name: str) -> dict:
    """A deep copy of preset ``name``; unknown names raise ConfigError listing the choices."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}'{did_you_mean(name, PRESETS)} (available: {', '.join(PRESETS)})")
    return copy.deepcopy(PRESETS[name])


def resolve(name_or_file: str | os.PathLike | Mapping | None = None,
            overrides: Mapping | None = None) -> tuple[str, dict]:
    """Preset name, JSON file or mapping of options -> (label, mapping with ``overrides`` deep-merged).

    The JSON file holds localizer options (as ``eval/presets/*.json``) or is a run folder's
    ``config.json``, whose resolved localizer (and preset name) it takes; a run folder stands for
    its ``config.json``. A mapping is such
    options itself (``bc.preset("accurate")``, maybe edited), labelled "custom".

    The mapping is checked by building a :class:`~bevclassic.localizer.LocalizerConfig` and each stage's
    options (:meth:`~bevclassic.localizer.LocalizerConfig.resolved`, which the result is: every option written
    out), so an unknown key raises here, before any work starts.
    """
    from .localizer import LocalizerConfig

    if name_or_file is None or name_or_file == "":
        name_or_file = DEFAULT_PRESET
    source = None  # the preset file, named by an error in its options
    if isinstance(name_or_file, Mapping):  # options themselves (bc.localize(preset=bc.preset("accurate")))
        base, label = name_or_file, "custom"
    elif not isinstance(name_or_file, (str, os.PathLike)):
        raise ConfigError(f"a preset is a name ({', '.join(PRESETS)}), a JSON file or a mapping of localizer "
                          f"options, got {type(name_or_file).__name__} {name_or_file!r:.40}")
    elif os.fspath(name_or_file).endswith(".json") or (os.fspath(name_or_file) not in PRESETS
                                                        and Path(name_or_file).is_dir()):  # a str or a Path
        # (a built-in name wins over a folder of that name: runs/<x>/fast is a common run folder name)
        path = Path(name_or_file)
        if path.is_dir():  # a run folder (what one has at hand to reproduce it): "unknown preset 'runs/x'"
            if not (path / "config.json").is_file():
                raise ConfigError(f"preset {path} is a folder that holds no config.json: a preset is a name "
                                  f"({', '.join(PRESETS)}), a JSON file or an eval run folder")
            path = path / "config.json"
        if not path.is_file():
            raise ConfigError(f"preset file not found: {path}")
        base, source = load_config_json(path), path
        if not isinstance(base, Mapping):
            raise ConfigError(f"{path}: a preset file must be a JSON object of localizer options, got "
                              f"{type(base).__name__}")
        label = path.stem
    else:
        if os.fspath(name_or_file) not in PRESETS and Path(name_or_file).is_file():  # p.yaml: not "unknown preset"
            raise ConfigError(f"{name_or_file}: a preset file is a JSON object of localizer options, named *.json")
        base = preset(os.fspath(name_or_file))
        label = os.fspath(name_or_file)
    from .evaluation import is_run_config

    if is_run_config(base):
        # a run folder's config.json: its resolved localizer reproduces that run
        label = base["preset"] if isinstance(base.get("preset"), str) else label
        base = base["localizer"]
    if overrides is not None and not isinstance(overrides, Mapping):  # a list of "k=v" strings, the CLI's form
        raise ConfigError(f"overrides must be a mapping of dotted keys to values (e.g. {{'frames': 2}}), got "
                          f"{type(overrides).__name__} {overrides!r:.60}")
    # every stage of the base named before the overrides: a stage renamed by one starts from its own defaults
    # whether or not the base spelled the old stage's name (its options stay as given: a derived option, such
    # as the place search's noise table of the channels, is derived again from what the overrides change)
    try:
        named = LocalizerConfig.from_mapping(base)
        if source is not None:
            named.resolved()  # its stages' options too (what a preset file mostly holds)
        base = named.to_mapping()
    except ConfigError as e:  # the file's own options, before any override: name the file
        if source is None:
            raise
        raise ConfigError(f"{source}: {e}") from None
    overrides = expand_dotted(overrides or {})  # dotted keys, as the message above and --set spell them
    merged = apply_overrides(_without_replaced(base, overrides), overrides)
    return label, LocalizerConfig.from_mapping(merged).resolved()


def _without_replaced(base: Mapping, overrides: Mapping) -> dict:
    """``base`` without the stage options whose value is a plain mapping that ``overrides`` sets: such an option is
    replaced whole (README, "Options and output"), also on a run folder's record, which writes every option out
    (merged into it, ``channels.walkway=0.5`` kept five channels the same override on the preset drops). The place
    search's noise table is merged channel by channel by its Config, so it stays."""
    import typing

    from . import registry

    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for kind in ("segmenter", "retriever", "aligner"):
        given, stage = overrides.get(kind), out.get(kind)
        if not (isinstance(given, Mapping) and isinstance(given.get("options"), Mapping)
                and isinstance(stage, Mapping) and isinstance(stage.get("options"), Mapping)):
            continue
        if given.get("name", stage.get("name")) != stage.get("name"):
            continue  # a renamed stage starts from the override alone (apply_overrides)
        try:
            hints = typing.get_type_hints(registry.get(kind, stage["name"]).cls.Config)
        except (ConfigError, TypeError, NameError):
            continue
        plain = {k for k in given["options"] if k != "place_noise" and k in hints
                 and (hints[k] is dict or typing.get_origin(hints[k]) in (dict, Mapping))}
        if "channels" in plain and "place_noise" not in given["options"] and "place_noise" in stage["options"]:
            # a record writes the noise table its channels derive: derived again from the new channels, unless
            # the base's was the user's own
            from .localizer import _stage_options

            rest = {k: v for k, v in stage["options"].items() if k != "place_noise"}
            if _stage_options(kind, stage["name"], rest).get("place_noise") == stage["options"]["place_noise"]:
                plain.add("place_noise")
        if plain:
            out[kind] = dict(stage, options={k: v for k, v in stage["options"].items() if k not in plain})
    return out


def write_mirror(folder: str | Path, *, overwrite: bool = False, option: str = "folder") -> list[Path]:
    """Write every preset as ``folder/<name>.json`` (the user-facing mirror).

    A file there that holds something else (a preset the user edited, as the mirror invites, or a file of
    theirs of that name) is replaced only with ``overwrite``: without it, nothing is written and
    :class:`~bevclassic.errors.ConfigError` names the files. A file that already holds the preset is left."""
    from ._io import atomic_write_text, check_out_dir

    folder = check_out_dir(folder, option=option)  # a file where the folder goes is named as such
    texts = {folder / f"{name}.json": json.dumps(cfg, indent=2) + "\n" for name, cfg in PRESETS.items()}
    if not overwrite:
        kept = []
        for p, text in texts.items():
            if p.is_file():
                try:
                    same = p.read_text(encoding="utf-8") == text
                except (OSError, UnicodeDecodeError):
                    same = False
                if not same:
                    kept.append(p.name)
            elif p.exists() or p.is_symlink():
                kept.append(p.name)
        if kept:
            many = len(kept) > 1
            raise ConfigError(f"{folder}: {', '.join(kept)} already there and not the preset{'s' if many else ''} "
                              f"(edited, or someone's file): nothing written; --overwrite (overwrite=True) replaces "
                              f"{'them' if many else 'it'}")
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for p, text in texts.items():
        atomic_write_text(p, text)  # whole or not at all; a full disk names the file
        out.append(p)
    return out

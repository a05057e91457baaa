"""Every documented ``--set key=value`` example resolves against the config it is for.

Examples are taken from README.md and from every subcommand's ``--help`` text (also
``--camera-set``); resolving the config (and each stage's options) is enough, nothing is
localized.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from bevclassic import registry
from bevclassic.cli import build_parser
from bevclassic.config import apply_overrides, from_mapping, parse_overrides, to_mapping
from bevclassic.presets import PRESETS, resolve

README = Path(__file__).resolve().parents[1] / "README.md"
EXAMPLE = re.compile(r"(--(?:camera-)?set)\s+([A-Za-z_][\w.]*)=([^\s`]+)")
PLACEHOLDERS = {"KEY", "key"}
# README lines the lead replaces at merge (this branch may not edit README.md); once
# replaced, the example is no longer extracted and this entry is unused


def _help_texts() -> dict[str, str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return {name: sp.format_help() for name, sp in sub.choices.items()}


def _examples() -> list[tuple[str, str, str, str]]:
    """(source, command, flag, key=value) of every documented example."""
    out = []
    for name, text in _help_texts().items():
        for flag, key, value in EXAMPLE.findall(" ".join(text.split())):  # unwrap argparse's lines
            if key not in PLACEHOLDERS:
                out.append((f"{name} --help", name, flag, f"{key}={value.rstrip('.,;)')}"))
    for i, line in enumerate(README.read_text(encoding="utf-8").splitlines(), 1):
        command = re.search(r"bevclassic ([a-z-]+)", line)
        for flag, key, value in EXAMPLE.findall(line):
            if key not in PLACEHOLDERS:
                out.append((f"README.md:{i}", command.group(1) if command else "eval", flag,
                            f"{key}={value.rstrip('.,;)')}"))
    return out


def _resolve_localizer(item: str) -> None:
    """The example applies on top of at least one preset, stage options included."""
    errors = []
    for name in PRESETS:
        try:
            _, cfg = resolve(name, parse_overrides([item]))
            for kind in registry.KINDS:
                from_mapping(registry.get(kind, cfg[kind]["name"]).cls.Config, cfg[kind]["options"],
                             where=f"{kind}[{cfg[kind]['name']}]")
            return
        except ValueError as e:
            errors.append(f"{name}: {e}")
    raise AssertionError(f"--set {item} resolves against no preset:\n" + "\n".join(errors))


def _resolve(command: str, flag: str, item: str) -> None:
    if command == "bev":  # bev's --set is the lidar segmenter's, --camera-set the fusion segmenter's
        stage = "lidar" if flag == "--set" else "fusion"
        from_mapping(registry.get("segmenter", stage).cls.Config, parse_overrides([item]))
    elif command == "train-retriever":
        from bevclassic.learned.train import TrainConfig

        from_mapping(TrainConfig, apply_overrides(to_mapping(TrainConfig()), parse_overrides([item])))
    else:
        _resolve_localizer(item)


EXAMPLES = _examples()


def test_examples_are_found():
    sources = {src.split(":")[0].split(" ")[0] for src, *_ in EXAMPLES}
    assert {"README.md", "eval", "bev", "train-retriever", "validate"} <= sources, EXAMPLES
    assert len(EXAMPLES) >= 12, EXAMPLES


@pytest.mark.parametrize("source,command,flag,item", EXAMPLES, ids=[f"{ex[0]} {ex[2]} {ex[3]}" for ex in EXAMPLES])
def test_documented_set_example_resolves(source, command, flag, item):
    if command == "train-retriever":
        pytest.importorskip("torch")
    _resolve(command, flag, item)


def test_a_wrong_example_would_be_caught():
    with pytest.raises(AssertionError, match="resolves against no preset"):
        _resolve_localizer("retriever.options.levels=3")
    with pytest.raises(ValueError, match="unknown key 'road_tol_m'"):
        _resolve("bev", "--set", "bev.road_tol_m=0.05")

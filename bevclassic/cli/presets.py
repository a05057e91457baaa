"""``bevclassic presets``: the named localizer configurations."""
from __future__ import annotations

import json

from . import failed, path, print_json


def add_arguments(p):
    # one of them: `--write DIR --show fast` wrote the mirror and showed nothing, without a word
    what = p.add_mutually_exclusive_group()
    what.add_argument("--json", action="store_true", help="print every preset's full config as JSON")
    what.add_argument("--show", metavar="NAME", help="print one preset's resolved config")
    what.add_argument("--write", type=path, metavar="DIR",
                      help="write every preset as DIR/<name>.json (the eval/presets mirror); a file there that "
                           "holds something else is kept unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="with --write: replace such files (an edited preset)")


def run(args) -> int:
    from ..errors import ConfigError
    from ..presets import DEFAULT_PRESET, DESCRIPTIONS, PRESETS, resolve, write_mirror

    if args.overwrite and not args.write:
        return failed(args, "--overwrite applies to --write", 2)
    if args.write:
        try:
            written = write_mirror(args.write, overwrite=args.overwrite, option="--write")
        except ConfigError as e:
            return failed(args, str(e), 1)
        for p in written:
            print(p)
        return 0
    if args.show:
        label, cfg = resolve(args.show)
        print(json.dumps(cfg, indent=2))
        return 0
    if args.json:
        print_json(PRESETS, indent=2)
        return 0
    for name, cfg in PRESETS.items():
        mark = " (default)" if name == DEFAULT_PRESET else ""
        stages = f"{cfg['segmenter']['name']} -> {cfg['retriever']['name']} -> {cfg['aligner']['name']}"
        print(f"{name:<11} {stages:<40} frames={cfg['frames']} top_k={cfg['top_k']}{mark}")
        print(f"{'':<11} {DESCRIPTIONS[name]}")
    return 0

"""``bevclassic plugins``: every registered stage with its options and defaults."""
from __future__ import annotations

import json

from . import print_json


def add_arguments(p):
    p.add_argument("--json", action="store_true", help="machine-readable output")


def run(args) -> int:
    from .. import registry

    rows = []
    for kind in registry.KINDS:
        rows.extend(registry.describe(kind))
    errors = registry.plugin_errors()
    if args.json:
        print_json({"stages": rows, "plugin_errors": errors}, indent=2)
        return 0
    for kind in registry.KINDS:
        print(f"{kind}s:")
        for r in (r for r in rows if r["kind"] == kind):
            src = "" if r["source"] == "builtin" else f"  [{r['source']}]"
            print(f"  {r['name']:<16} {r['summary']}{src}")
            for k, v in r["config"].items():
                rng = r["ranges"].get(k)
                print(f"      {k} = {json.dumps(v)}" + (f"   ({rng})" if rng and rng != "a finite number" else ""))
            if r.get("config_error"):  # a Config with a required option: no defaults to list, and why
                print(f"      ({r['config_error']})")
    for name, err in errors.items():
        print(f"plugin {name!r} failed to load: {err}")
    return 0

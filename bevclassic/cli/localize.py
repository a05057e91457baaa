"""``bevclassic localize DATASET --id ID --out DIR``: field-debugging bundle for one sample."""
from __future__ import annotations

import sys

from .._io import check_out_dir, check_own_folder
from . import failed, path


def add_arguments(p):
    p.add_argument("dataset", type=path, help="dataset folder (format v1)")
    p.add_argument("--id", required=True, dest="sample_id", help="sample id (from samples.jsonl)")
    p.add_argument("--out", type=path, required=True, help="bundle folder (composite.png, bundle.json, ...)")
    p.add_argument("--preset", type=path, default=None,
                   help="preset name, a JSON config file or an eval run folder (its config.json); default: fast")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (repeatable)")
    from . import add_allow_outside, add_verbosity

    add_allow_outside(p)
    add_verbosity(p, quiet="print only the ACCEPT/REJECT line", verbose="also every hypothesis and the reason")


def run(args) -> int:
    if not args.sample_id.strip():  # "$ID" unset: was "no sample with id ''" (exit 1), after reading the dataset
        return failed(args, "--id: an empty sample id (an unset variable in a script?)", 2)
    check_out_dir(args.out)  # before any work
    check_own_folder(args.out, "bundle.json", "localize bundle")
    from ..config import parse_overrides
    from ..dataset import Dataset
    from ..debug import write_bundle
    from ..errors import ConfigError
    from ..localizer import Localizer
    from ..presets import resolve

    try:
        label, config = resolve(args.preset, parse_overrides(args.overrides))
        loc = Localizer(config)
    except ConfigError as e:
        return failed(args, str(e), 2)
    ds = Dataset(args.dataset, allow_outside=args.allow_outside_paths)
    try:
        sample = ds[args.sample_id]
    except KeyError as e:
        return failed(args, str(e.args[0]), 1)
    from ..errors import DatasetError
    from ..evaluation import _preflight

    try:  # eval's check, which names the file, line and key ("key 'sensors.lidar': ..." named neither)
        _preflight(ds, [sample], config, outcome="nothing was localized", retriever=loc.retriever)
    except DatasetError as e:
        return failed(args, str(e), 1)
    b = write_bundle(ds, args.sample_id, loc, args.out, config_record={"preset": label, "localizer": config})
    verdict = "ok" if b["ok"] else f"not localized: {b['reason']}"
    from ..integrity import uncalibrated_reason
    from ..segmentation.auto import made_by

    # the bundle decides (debug.write_bundle): p_2m null under calibration none, where "REJECT p_2m 0.000"
    # would read as a confident rejection; accept null also for an aligner the tables were not fitted on
    # (orb, sift), whose p_2m no threshold can be read on, and for a BEV of this sample's own kind no table
    # was fitted on (auto on a cameras-only sample), as the localizer decided it
    why = uncalibrated_reason(loc.config, made_by(loc.config.segmenter.name, sample.query is not None,
                                                  sample.sensors))
    unrated = b["p_2m"] is None
    decided = b["accept"] is not None
    decision = ("ACCEPT" if b["accept"] else "REJECT") if decided else "UNRATED"
    p_text = ("no p_2m (calibration none)" if unrated else
              f"p_2m {b['p_2m']:.3f}" + ("" if decided else " (not calibrated)"))
    if args.quiet:  # one line a script can grep (the note on stderr, where it cannot break the grep)
        print(f"{args.sample_id}: {decision} {p_text}")
        if why:
            print(f"bevclassic localize: note: {why}", file=sys.stderr)
        return 0
    print(f"{args.sample_id}: {verdict}")
    # the value in the column of the lines below ("pose      x=..."): UNRATED, a letter longer, pushed it one right
    print(f"  {decision:<10}{p_text}" + (f" (threshold accept_p_2m {b['accept_p_2m']:.2f})" if decided else ""))
    if why:
        print(f"  note      {why}")
    if b["pose"]:
        p = b["pose"]
        print(f"  pose      x={p['x']:.2f} y={p['y']:.2f} yaw={p['yaw']:.4f} rad "
              f"(confidence {b['confidence']:.2f})")
    if b["hypotheses"]:
        h = b["hypotheses"][0]
        print(f"  best hypothesis x={h['pose']['x']:.2f} y={h['pose']['y']:.2f} yaw={h['pose']['yaw']:.4f} rad "
              f"p_2m {h['p_2m']:.3f} ({len(b['hypotheses'])} in all)")
    else:
        print("  best hypothesis none")
    if args.verbose:
        for i, h in enumerate(b["hypotheses"], 1):
            print(f"  H{i}        x={h['pose']['x']:.2f} y={h['pose']['y']:.2f} yaw={h['pose']['yaw']:.4f} rad "
                  f"p_2m {h['p_2m']:.3f}")
    if b["truth"]:
        t = b["truth"]
        print(f"  truth     x={t['x']:.2f} y={t['y']:.2f} yaw={t['yaw']:.4f} rad")
    if b["error"]:
        print(f"  error     {b['error']['position_m']:.2f} m, {b['error']['heading_deg']:.2f} deg")
    want = loc.config.frames
    if want > 1:  # eval says when fewer frames were fused than asked; so does the debugging bundle now
        fewer = (" (fewer than asked: the sample's history is shorter, a history frame cannot reach the query, or "
                 "the BEV is built from sensors, which fuse their own sweeps)" if b["frames_used"] < want else "")
        print(f"  frames    {b['frames_used']} of {want} fused{fewer}")
    # "(truth cell None)" for a sample without a pose, or with its truth outside the window: None read as a defect
    truth_cell = (f"truth cell {b['true_cell']}" if b["true_cell"] is not None else
                  "the truth is outside the window" if b["truth"] else
                  "the sample has no true pose: no error or verdict")
    # a query declined before retrieval ranked any cell printed "top-1 cell None"
    print(f"  top-1 cell {b['cell'] if b['cell'] is not None else 'none (no cell was ranked)'} ({truth_cell})")
    if b.get("window_search"):  # where the search met and lost the truth (bevclassic.diagnosis)
        print(f"  verdict   {b['window_search']['message']}")
    if b.get("place_search"):
        print(f"  place search  {b['place_search']['stage']}")
    print(f"  timings   " + ", ".join(f"{k} {1000 * v:.0f} ms" for k, v in b["timings_s"].items()))
    print(f"  bundle    {args.out}/composite.png, {args.out}/bundle.json")
    return 0

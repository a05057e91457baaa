"""``bevclassic train-retriever``: train the learned cross-attention retriever.

Example::

    bevclassic train-retriever data/train_a data/train_b --out models/tiny.pt --epochs 6 \\
        --val data/heldout
    bevclassic eval data/heldout --preset learned --set retriever.options.model=models/tiny.pt

Needs torch (``pip install 'bevclassic[learned]'``). Each finished epoch's model is kept in
``MODEL.partial`` while training runs (an earlier MODEL is replaced only at the end): a run
stopped by Ctrl-C or SIGTERM keeps its last finished epoch there, usable as a model.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from .._io import check_out_file
from . import failed, path


def add_arguments(p):
    p.add_argument("datasets", type=path, nargs="+", metavar="DATASET", help="training dataset folder(s), format v1")
    p.add_argument("--out", type=path, required=True, metavar="MODEL", help="model file to write (e.g. model.pt)")
    p.add_argument("--val", type=path, metavar="DATASET", help="held-out dataset scored after every epoch")
    from . import add_allow_outside

    add_allow_outside(p)
    p.add_argument("--epochs", type=int, default=None, help="passes over the training data (default 10)")
    p.add_argument("--batch-size", type=int, default=None, help="search windows per optimiser step (default 16)")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (AdamW; default 0.002)")
    p.add_argument("--windows-per-sample", type=int, default=None,
                   help="random search windows drawn per sample and epoch (default 4)")
    p.add_argument("--backbone", choices=("tiny", "pool", "dinov2"), default=None,
                   help="feature backbone: pool (default: fixed multi-scale class fractions, no "
                        "weights), tiny (small CNN), dinov2 (local checkpoint, frozen)")
    p.add_argument("--backbone-weights", type=path, metavar="PATH",
                   help="local DINOv2 ViT/14 checkpoint (for --backbone dinov2; nothing is downloaded)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any training option, e.g. --set sigma_d=30 --set lambda_ce=0.5 --set model.dim=64 "
                        "--set model.train_backbone=true (repeatable)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: the toolkit targets shared CPU machines; 0: torch's own count, "
                        "one a core)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the window draws and the initial weights (default 0: a rerun is the same run)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _config(args):
    from ..config import apply_overrides, from_mapping, parse_overrides, to_mapping
    from ..learned.train import TrainConfig

    base = to_mapping(TrainConfig())
    flags = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr,
             "windows_per_sample": args.windows_per_sample, "seed": args.seed}
    over: dict = {k: v for k, v in flags.items() if v is not None}
    model_over = {}
    if args.backbone is not None:
        model_over["backbone"] = args.backbone
    if args.backbone_weights is not None:
        model_over["backbone_weights"] = args.backbone_weights
    if model_over:
        over["model"] = model_over
    merged = apply_overrides(apply_overrides(base, over), parse_overrides(args.set))
    return from_mapping(TrainConfig, merged, where="train-retriever")


def run(args) -> int:
    from .._io import check_own_file
    from ..errors import InputError

    def ours(path: Path) -> bool:
        # torch.save writes a zip archive holding ARCHIVE/data.pkl: any other file (a numpy .npz is a
        # zip too) is someone's
        import zipfile

        try:
            with zipfile.ZipFile(path) as z:
                return any(n.endswith("/data.pkl") or n == "data.pkl" for n in z.namelist())
        except zipfile.BadZipFile:
            return False

    try:  # before training, not after it
        check_own_file(check_out_file(args.out), ours, "a model file (torch.save's archive)")
    except InputError as e:
        return failed(args, str(e), 1)
    from .._optional import require
    from ..errors import ConfigError

    torch = require("torch")
    # every option is checked before any dataset is read (--lr nan, --batch-size 0, --epochs 0 ...)
    try:
        config = _config(args)
        from ..learned.retriever import MAX_THREADS

        if config.model.backbone_weights and config.model.backbone != "dinov2":  # read by nothing, not even checked
            raise ConfigError(f"--backbone-weights applies to --backbone dinov2 (this run's backbone: "
                              f"{config.model.backbone})")

        if args.threads < 0:
            raise ConfigError(f"--threads must be >= 0 (0: torch's default), got {args.threads}")
        if args.threads > MAX_THREADS:
            raise ConfigError(f"--threads must be at most {MAX_THREADS} (0: torch's default), got {args.threads}")
    except ConfigError as e:
        return failed(args, str(e), 2)
    from ..dataset import Dataset
    from ..learned.nets import save_model
    from ..learned.train import evaluate, train

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    train_sets = [Dataset(d, allow_outside=args.allow_outside_paths) for d in args.datasets]
    val = Dataset(args.val, allow_outside=args.allow_outside_paths) if args.val else None
    from .._io import first_spellings

    # the val scores of samples trained on read as held-out ones; a set given twice weighs double
    first = first_spellings([*args.datasets, args.val or ""])
    for i, d in enumerate(args.datasets):
        if first[i] < i:
            print(f"bevclassic train-retriever: note: {d} is given twice (as {args.datasets[first[i]]}): "
                  "its samples are drawn twice as often as the other datasets' ones", file=sys.stderr)
    if args.val and first[-1] < len(args.datasets):
        print(f"bevclassic train-retriever: note: --val {args.val} is also a training dataset: its val scores "
              "are of samples trained on, not held out", file=sys.stderr)
    progress = None
    if not args.quiet:
        from tqdm import tqdm

        def progress(it, total, desc):
            return tqdm(it, total=total, desc=desc, leave=False, file=sys.stderr)

    def on_note(text):
        print(f"bevclassic train-retriever: note: {text}", file=sys.stderr)

    def on_epoch(rec):
        line = (f"epoch {rec['epoch']:>3}  loss {rec['loss']:.4f}  train top-1x1 {rec['train_top1']:.3f} "
                f"top-3x3 {rec['train_top3x3']:.3f}  ({rec['seconds']:.1f} s)")
        if "val_loss" in rec:
            line += (f"  | val loss {rec['val_loss']:.4f} top-1x1 {rec['val_top1']:.3f} "
                     f"top-3x3 {rec['val_top3x3']:.3f} (chance {rec['val_chance_top3x3']:.3f})")
        print(line, flush=True)

    n = sum(len(d) for d in train_sets)
    print(f"training the learned retriever ({config.model.backbone} backbone) on {n} samples "
          f"from {len(train_sets)} dataset(s), {config.epochs} epochs", flush=True)
    from ..config import to_mapping
    from . import Terminated

    partial = Path(args.out + ".partial")
    done = {"epochs": 0}

    def checkpoint(model, history):  # an interrupted run kept nothing (hours of epochs lost)
        save_model(partial, model, meta={"train_config": to_mapping(config), "history": list(history),
                                         "datasets": [str(d) for d in args.datasets], "val": args.val,
                                         "epochs_done": len(history), "finished": False})
        done["epochs"] = len(history)

    try:
        result = train(train_sets, config=config, val=val, progress=progress, on_epoch=on_epoch,
                       checkpoint=checkpoint, on_note=on_note)
    except (KeyboardInterrupt, Terminated):
        if done["epochs"]:
            print(f"bevclassic train-retriever: stopped in epoch {done['epochs'] + 1} of {config.epochs}; the "
                  f"model of epoch {done['epochs']} is kept in {partial} (use it as a model, or train again)",
                  file=sys.stderr)
        raise
    meta = {"train_config": to_mapping(config), "history": result.history,
            "datasets": [str(d) for d in args.datasets], "val": args.val}
    save_model(args.out, result.model, meta=meta)
    partial.unlink(missing_ok=True)
    summary = {"model": args.out, "final_loss": result.history[-1]["loss"] if result.history else None}
    if val is not None:
        summary.update({f"val_{k}": v for k, v in evaluate(result.model, val, config=config).items()})
    print(json.dumps(summary, indent=2))
    print(f"use it with: bevclassic eval DATASET --preset learned --set retriever.options.model={args.out}")
    return 0

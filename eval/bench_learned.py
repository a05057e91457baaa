"""Benchmark: train the learned retriever (CPU, one thread) on synthetic towns and
score it on a held-out town beside the classical retrievers.

Writes ``eval/results/learned.md`` (with the command that reproduces it). Needs torch.

    python eval/bench_learned.py                       # the committed table
    python eval/bench_learned.py --epochs 1 --samples 40 --test-samples 40 --out /tmp/l.md  # quick
"""
from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import _common
from _common import REPO, Column


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="/tmp/bevclassic-bench-learned", help="where the synthetic datasets go")
    p.add_argument("--train-seeds", type=int, nargs="+", default=[11, 12, 13, 14])
    p.add_argument("--samples", type=int, default=250, help="samples per training town")
    p.add_argument("--test-seed", type=int, default=21, help="held-out town (never seen in training)")
    p.add_argument("--test-samples", type=int, default=200)
    p.add_argument("--level", default="noisy", help="query corruption of train and test sets")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--windows-per-sample", type=int, default=3)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="training options (see bevclassic train-retriever --set)")
    p.add_argument("--classical", nargs="*", default=["pyramid", "correlation"],
                   help="classical retrievers scored on the same held-out samples")
    p.add_argument("--classical-limit", type=int, default=100, help="held-out samples for classical ones")
    p.add_argument("--model", default=None, help="also save the trained model here")
    p.add_argument("--out", default=str(REPO / "eval" / "results" / "learned.md"))
    p.add_argument("--pipeline-only", action="store_true",
                   help="no training: run `bevclassic eval` with --model (preset learned) and preset "
                        "fast on the first --pipeline-limit held-out samples, write --out")
    p.add_argument("--pipeline-limit", type=int, default=40)
    return p.parse_args(argv)


def pipeline_table(args, argv) -> int:
    """End-to-end: the learned preset with a trained model vs the default classical preset."""
    import subprocess
    import tempfile

    if not args.model or not Path(args.model).is_file():
        print("--pipeline-only needs --model MODEL (a trained model file)", file=sys.stderr)
        return 2
    test_dir = ensure_dataset(Path(args.data) / f"test_{args.test_seed}", seed=args.test_seed,
                              samples=args.test_samples, level=args.level)
    rows = []
    cmds = []
    for preset, extra in (("learned", ["--set", f"retriever.options.model={args.model}",
                                       "--set", "retriever.options.threads=1"]), ("fast", [])):
        run = Path(tempfile.mkdtemp(prefix=f"bench_learned_{preset}_"))
        cmd = [sys.executable, "-m", "bevclassic", "eval", str(test_dir), "--out", str(run), "--preset", preset,
               "--limit", str(args.pipeline_limit), "--quiet", "--no-plots", *extra]
        cmds.append("bevclassic " + " ".join(shlex.quote(c) for c in cmd[3:]))
        subprocess.run(cmd, check=True, cwd=REPO)
        m = json.loads((run / "metrics.json").read_text())["splits"]["overall"]
        rows.append((preset, m))
        print(preset, {k: m[k] for k in ("n", "top1x1", "top3x3")}, m["recall_m"], flush=True)
    lines = _common.header("Learned retriever end to end (preset `learned` vs the default `fast`)", __file__, argv)
    lines += ["It runs:", ""] + [f"    {c}" for c in cmds]
    lines += ["", f"Held-out synthetic town (seed {args.test_seed}, level `{args.level}`), first "
              f"{args.pipeline_limit} samples; both presets align the top cell with the correlation aligner.", ""]
    lines += _common.markdown_table(
        ["preset", "samples", *(Column(t, fmt=".3f") for t in ("top-1x1", "top-3x3", "R@1 m", "R@2 m", "R@5 m")),
         Column("median error (m)", fmt=".1f")],
        [(preset, m["n"], m["top1x1"], m["top3x3"], m["recall_m"]["1"], m["recall_m"]["2"], m["recall_m"]["5"],
          m["median_error_m"]) for preset, m in rows])
    out = Path(args.out)
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


def ensure_dataset(root: Path, *, seed: int, samples: int, level: str) -> Path:
    from bevclassic.synth.dataset import write_dataset

    meta = root / "synth.json"
    if meta.is_file():
        d = json.loads(meta.read_text())
        lv = d.get("level")
        lv = lv.get("name") if isinstance(lv, dict) else lv
        if d.get("seed") == seed and d.get("samples") == samples and lv == level:
            return root
    write_dataset(root, seed=seed, samples=samples, level=level, overwrite=True)
    return root


def classical_scores(name: str, dataset, limit: int) -> dict:
    from bevclassic import registry

    r = registry.create("retriever", name, {})
    hit1 = hit3 = n = 0
    cpu = 0.0
    for s in dataset.samples[:limit]:
        window, grid = dataset.load_window(s)
        t0 = time.process_time()
        res = r.retrieve(dataset.load_query(s), r.prepare(window, grid))
        cpu += time.process_time() - t0
        truth = grid.cell_of(s.pose.xy)
        n += 1
        if res.ok and res.best is not None:
            hit1 += res.best.cell == truth
            hit3 += grid.cells_within(res.best.cell, truth)
    return {"n": n, "top1": hit1 / n, "top3x3": hit3 / n, "ms_per_query": 1000 * cpu / n}


def main(argv=None) -> int:
    args = parse_args(argv)
    _common.setup_process()
    if args.pipeline_only:
        return pipeline_table(args, argv)
    import torch

    torch.set_num_threads(1)  # the benchmark machine is shared: one core
    from bevclassic.cli.train_retriever import _config
    from bevclassic.config import to_mapping
    from bevclassic.dataset import Dataset
    from bevclassic.learned.nets import save_model
    from bevclassic.learned.train import evaluate, train

    data = Path(args.data)
    train_dirs = [ensure_dataset(data / f"train_{s}", seed=s, samples=args.samples, level=args.level)
                  for s in args.train_seeds]
    test_dir = ensure_dataset(data / f"test_{args.test_seed}", seed=args.test_seed,
                              samples=args.test_samples, level=args.level)
    ns = argparse.Namespace(epochs=args.epochs, batch_size=None, lr=None,
                            windows_per_sample=args.windows_per_sample, seed=None, backbone=None,
                            backbone_weights=None, set=args.set)
    config = _config(ns)
    train_sets = [Dataset(d) for d in train_dirs]
    test = Dataset(test_dir)

    history = []

    def on_epoch(rec):
        history.append(rec)
        print(f"epoch {rec['epoch']}: loss {rec['loss']:.4f} val top-3x3 {rec.get('val_top3x3', float('nan')):.3f} "
              f"({rec['seconds']:.0f} s)", flush=True)

    t0, c0 = time.perf_counter(), time.process_time()
    result = train(train_sets, config=config, val=test, on_epoch=on_epoch)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if args.model:
        save_model(args.model, result.model, meta={"train_config": to_mapping(config), "history": history})
    learned = evaluate(result.model, test, config=config)
    print("learned:", learned, flush=True)
    classical = {}
    for name in args.classical:
        classical[name] = classical_scores(name, test, args.classical_limit)
        print(name, classical[name], flush=True)

    m = config.model
    lines = _common.header(f"Learned cross-attention retriever (`{config.model.backbone}` backbone, CPU)",
                           __file__, argv)
    lines += [
        f"Torch {torch.__version__}, one thread, {platform.machine()}; "
        f"the machine was shared with other jobs, so wall times are pessimistic: "
        f"training process time {cpu / 60:.1f} min, wall {wall / 60:.1f} min.",
        "",
        f"Training: {len(args.train_seeds)} synthetic towns (seeds {', '.join(map(str, args.train_seeds))}) x "
        f"{args.samples} samples, level `{args.level}`, {args.epochs} epochs x {args.windows_per_sample} random "
        f"windows per sample (paper rule: truth within +-200 m of the window centre), random query heading, "
        f"random world rotation by 90 degrees / mirror. Held-out: a town never seen in training (seed "
        f"{args.test_seed}), {learned['n']} samples, each on its own 500 m window (10 x 10 cells of 50 m).",
        "",
        f"Model: backbone `{m.backbone}` (train_backbone={str(m.train_backbone).lower()}), input "
        f"{m.resolution} m/px, {m.query_size_m:.0f} m query, D={m.dim}, {m.heads} heads, "
        f"{history[-1]['trainable_parameters'] if history else '?'} trainable parameters; loss = BCE + "
        f"{config.lambda_ce} x soft CE (sigma_d = {config.sigma_d} m); AdamW lr {config.lr}, batch {config.batch_size}.",
        "",
        "## Held-out town",
        "",
        "Chance = a uniformly random cell. Windows are drawn around the truth (uniform +-200 m), so "
        "answering the window-centre cell already beats chance: that prior is the bar to clear.",
        "",
    ]
    held_out = [("learned (this run)", learned["n"], learned["top1"], learned["top3x3"], learned["chance_top3x3"],
                 f"{learned['ms_per_query']:.1f} (query half; map half once per window)"),
                ("always the window-centre cell (prior, ignores the query)", learned["n"], None,
                 learned["centre_top3x3"], None, None)]
    held_out += [(f"{name} (classical)", r["n"], r["top1"], r["top3x3"], None, f"{r['ms_per_query']:.0f} (incl. prepare)")
                 for name, r in classical.items()]
    lines += _common.markdown_table(["retriever", "samples", Column("top-1x1", fmt=".3f"), Column("top-3x3", fmt=".3f"),
                                     Column("chance top-3x3", fmt=".3f"), "ms/query (process, 1 core)"], held_out)
    lines += ["", "## Training curve", ""]
    lines += _common.markdown_table(
        [Column("epoch", "epoch"), Column("train loss", "loss", ".4f"), Column("train top-3x3", "train_top3x3", ".3f"),
         Column("held-out loss", lambda h: h.get("val_loss"), ".4f"),
         Column("held-out top-1x1", lambda h: h.get("val_top1"), ".3f"),
         Column("held-out top-3x3", lambda h: h.get("val_top3x3"), ".3f"), Column("seconds (wall)", "seconds", ".0f")],
        history)
    retrieval_md = REPO / "eval" / "results" / "retrieval.md"
    lines += ["", "Classical retrievers on their own benchmark: "
              + ("`eval/results/retrieval.md`." if retrieval_md.is_file() else "`eval/results/retrieval.md` (not yet written).")]
    lines += ["", "Other runs: `eval/results/learned_tiny_cnn.md` (the tiny CNN backbone, fine-tuned), "
              "`eval/results/learned_pipeline.md` (preset `learned` end to end, `--pipeline-only`)."]
    lines += ["", "Paper (nuScenes val, DINOv2 backbone): top-1x1 46.7 %, top-3x3 86.4 %; these synthetic numbers "
              "are not comparable with them, only with the classical rows above."]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

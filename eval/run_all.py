"""Regenerate the committed results tables (eval/results/*.md) from scratch.

    PYTHONPATH=. .venv/bin/python eval/run_all.py                 # everything: benches + pipeline + throughput
    PYTHONPATH=. .venv/bin/python eval/run_all.py --only pipeline # just eval/results/pipeline.md

1. Every other engineer's benchmark script present (``eval/bench_*.py``) is run as
   ``python eval/bench_<name>.py`` (each writes its own ``eval/results/<name>.md``), with this
   checkout first on ``PYTHONPATH`` so that it measures the code run_all imports.
2. Pipeline: synthetic towns at levels clean / noisy / hard, each with 8-frame history
   (odometry drift simulated by :mod:`bevclassic.synth`), evaluated with the default
   preset at frames = 1, 2, 4, 8 on the *same* samples -> ``eval/results/pipeline.md``.
3. Throughput: a 1,000-sample noisy dataset with the default preset and 2 workers
   -> ``eval/results/pipeline_throughput.md``.

Work folders go under ``--work`` (default ``runs/run_all``); eval runs there are
resumable, so an interrupted run_all picks up where it stopped.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import _common
from _common import REPO, Column, pct

LEVELS = ("clean", "noisy", "hard")
FRAMES = (1, 2, 4, 8)


def _dataset(root: Path, *, seed: int, samples: int, level: str, frames: int) -> Path:
    from bevclassic.dataset import Dataset
    from bevclassic.synth import write_dataset

    marker = root / "samples.jsonl"
    if marker.is_file():
        try:
            if len(Dataset(root)) == samples:
                return root
        except Exception:  # noqa: BLE001 - a half-written dataset is rebuilt
            pass
    write_dataset(root, seed=seed, samples=samples, level=level, frames=frames, overwrite=True)
    return root


def _machine_note() -> str:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} at the end of the run "
            "(the machine is shared with other engineers; wall times are noisy, CPU ms per query "
            "is measured with time.process_time() in the worker)")


def run_benches(python: str) -> list[tuple[str, int, float]]:
    out = []
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    for script in sorted((REPO / "eval").glob("bench_*.py")):
        t0 = time.perf_counter()
        print(f"[run_all] {script.name} ...", flush=True)
        rc = subprocess.call([python, str(script)], cwd=REPO, env=env)
        out.append((script.name, rc, time.perf_counter() - t0))
        print(f"[run_all] {script.name} exit {rc} in {out[-1][2]:.0f} s", flush=True)
    return out


def _add_wall(out: Path, wall: float, new: int) -> float:
    """Accumulate the eval wall time of a run folder across resumed calls; returns the total."""
    path = out / "run_all_wall.json"
    rec = json.loads(path.read_text()) if path.is_file() else {"wall_s": 0.0, "samples": 0}
    if new:
        rec = {"wall_s": rec["wall_s"] + wall, "samples": rec["samples"] + new}
        path.write_text(json.dumps(rec) + "\n")
    return rec["wall_s"]


def run_pipeline(work: Path, *, samples: int, seed: int, workers: int, preset: str) -> Path:
    from bevclassic.config import parse_overrides
    from bevclassic.evaluation import evaluate
    from bevclassic.presets import resolve
    from bevclassic.report import compare_table, load_run

    sections = []
    verdicts = []
    total_wall = 0.0
    for level in LEVELS:
        data = _dataset(work / "data" / f"{level}_s{seed}_n{samples}", seed=seed, samples=samples,
                        level=level, frames=max(FRAMES))
        rows = []
        for frames in FRAMES:
            label, cfg = resolve(preset, parse_overrides([f"frames={frames}"]))
            out = work / "runs" / f"{level}_f{frames}"
            t0 = time.perf_counter()
            run = evaluate(data, out, cfg, label=label, workers=workers)
            wall = time.perf_counter() - t0
            print(f"[run_all] {level} frames={frames}: {wall:.0f} s", flush=True)
            total_wall += _add_wall(out, wall if run.new else 0.0, run.new)
            metrics, record = load_run(out)
            rows.append((f"{level}, {frames} frame{'s' if frames > 1 else ''}", metrics, record))
        table = compare_table(rows)
        r1 = [m["splits"]["overall"]["recall_m"]["1"] for _, m, _ in rows]
        t1 = [m["splits"]["overall"]["top1x1"] for _, m, _ in rows]
        mono = all(b >= a for a, b in zip(r1, r1[1:]))
        verdicts.append((level, r1, t1, mono))
        sections.append(f"### {level}\n\n{table}")
        if level == "hard":
            for split in ("night", "rain"):
                sections.append(f"### hard, {split} samples only\n\n{compare_table(rows, split=split)}")
    argv = ["--only", "pipeline", "--samples", samples, "--seed", seed, "--workers", workers, "--preset", preset]
    lines = _common.header("Pipeline: synthetic towns, levels x frames", __file__, argv)
    lines += [f"- data: `bevclassic.synth.write_dataset(seed={seed}, samples={samples}, level=L, frames=8)` "
             "per level (1 km town, paper protocol: 500 m window, truth within +-200 m of its centre, "
             "heading unknown; 20 % night, 20 % rain); the same samples are evaluated with 1, 2, 4 and 8 "
             "fused frames (history 5 m apart, odometry drift 1.5 % of distance + 0.2 deg per step)",
             f"- preset `{preset}` (`bevclassic presets --show {preset}`) with `--set frames=K`; "
             "fusion: mean over the frames that observed each pixel",
             f"- {_machine_note()}",
             f"- eval wall time of the 12 runs {total_wall:.0f} s with {workers} worker(s) "
             "(dataset generation excluded)", "",
             "## More frames on each level (Recall@1 m, overall)", ""]
    for level, r1, t1, mono in verdicts:
        seq = " -> ".join(pct(v, unit="%") for v in r1)
        tseq = " -> ".join(pct(v, unit="%") for v in t1)
        lines.append(f"- {level}: R@1 m {seq}; top-1x1 {tseq} (frames 1/2/4/8): "
                     + ("never worse with more frames" if mono else "NOT monotone: more frames made it worse"))
    lines += ["", "## Tables (overall split)", ""] + sections
    path = REPO / "eval" / "results" / "pipeline.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"[run_all] wrote {path}", flush=True)
    return path


def run_throughput(work: Path, *, samples: int, seed: int, workers: int, preset: str) -> Path:
    from bevclassic.evaluation import evaluate
    from bevclassic.presets import resolve

    t0 = time.perf_counter()
    data = _dataset(work / "data" / f"throughput_noisy_s{seed}_n{samples}", seed=seed, samples=samples,
                    level="noisy", frames=1)
    gen = time.perf_counter() - t0
    out = work / "runs" / f"throughput_{samples}"
    if out.exists():  # a throughput run must not resume: time all samples
        import shutil

        shutil.rmtree(out)
    label, cfg = resolve(preset)
    c0 = time.perf_counter()
    run = evaluate(data, out, cfg, label=label, workers=workers)
    wall = time.perf_counter() - c0
    o = run.metrics["splits"]["overall"]
    t = run.metrics["timing"]
    goal = 300.0
    argv = ["--only", "throughput", "--throughput-samples", samples, "--seed", seed, "--workers", workers,
            "--preset", preset]
    lines = _common.header("Pipeline throughput", __file__, argv)
    lines += _common.markdown_table(
        ["samples", "level", "preset", "workers", Column("eval wall (s)", fmt=".0f"), Column("goal (s)", fmt=".0f"),
         "met", Column("CPU ms/query", fmt=".0f"), Column("mean wall ms/query", fmt=".0f"),
         *(Column(t, fmt=lambda v: pct(v, unit="%")) for t in ("top-1x1", "R@1 m", "R@2 m"))],
        [(samples, "noisy", label, workers, wall, goal, "yes" if wall < goal * samples / 1000 else "NO",
          t["mean_cpu_ms"], 1000 * t["mean_time_s"], o["top1x1"], o["recall_m"]["1"], o["recall_m"]["2"])])
    lines += ["",
             f"- CPU-bound estimate on {workers} otherwise idle cores: {samples} x {t['mean_cpu_ms']:.0f} ms / "
             f"{workers} = {samples * t['mean_cpu_ms'] / 1000 / workers:.0f} s "
             f"({'under' if samples * t['mean_cpu_ms'] / 1000 / workers < goal * samples / 1000 else 'over'} "
             f"the goal); the measured wall time above is what a machine shared by ~7 engineers gave "
             f"(each worker got about {t['mean_cpu_ms'] / (1000 * t['mean_time_s']):.0%} of a core)",
             f"- per stage, mean wall ms: " + ", ".join(f"{k} {v:.0f}" for k, v in t["stage_mean_ms"].items()),
             f"- dataset generation (not part of the goal): {gen:.0f} s",
             f"- goal: 1,000 noisy samples in under 5 minutes on 2 cores "
             f"(scaled to {samples} samples: {goal * samples / 1000:.0f} s)",
             f"- {_machine_note()}"]
    path = REPO / "eval" / "results" / "pipeline_throughput.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"[run_all] wrote {path}", flush=True)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", choices=("benches", "pipeline", "throughput"), action="append",
                   help="run only these parts (repeatable; default all)")
    p.add_argument("--work", default=str(REPO / "runs" / "run_all"))
    p.add_argument("--samples", type=int, default=100, help="samples per level for pipeline.md")
    p.add_argument("--throughput-samples", type=int, default=1000)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--preset", default="fast")
    args = p.parse_args(argv)
    _common.setup_process()
    parts = args.only or ["benches", "pipeline", "throughput"]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    summary = {}
    if "benches" in parts:
        summary["benches"] = run_benches(sys.executable)
    if "pipeline" in parts:
        summary["pipeline"] = str(run_pipeline(work, samples=args.samples, seed=args.seed,
                                               workers=args.workers, preset=args.preset))
    if "throughput" in parts:
        summary["throughput"] = str(run_throughput(work, samples=args.throughput_samples, seed=args.seed,
                                                   workers=args.workers, preset=args.preset))
    print(json.dumps(summary, indent=2, default=str))
    failed = [b for b in summary.get("benches", []) if b[1] != 0]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

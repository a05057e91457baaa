"""report.md for an eval run and the multi-run comparison table (``eval-compare``).

The tables follow the paper's: coarse accuracy (top-1x1, top-3x3); absolute and
scaled recall (Recall@1/2/5/10 m; scaled = thresholds x 200/30); heading recall
(1/3/5 deg); per context (day, night, rain, overall). The paper's published
numbers (nuScenes val, learned BEV + learned retrieval) sit beside ours where the
paper gives them; '-' where it does not.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

from ._checks import is_finite_number

__all__ = ["PAPER", "pct", "write_report", "render_report", "compare_table", "load_run"]

#: BEVMapMatch (Sural & Rajkumar), nuScenes val; strings because some are ranges.
PAPER: dict[str, str] = {
    "top1x1": "46.7%", "top3x3": "86.4%",
    "top1x1_gt": "50.9%", "top3x3_gt": "89.9%",
    "recall_1": "38.5-39.8%", "recall_2": "52-54%",
}


#: the most rows of the "Not localized" table (the rest are counted in one row)
REASON_ROWS = 20


def pct(v, nd: int = 1, unit: str = "%") -> str:
    """A fraction in [0, 1] as a percentage with ``nd`` decimals (``0.4567`` -> ``"45.7%"``);
    ``"-"`` for None or NaN (an empty split). ``unit=""`` for table cells under a "%" header."""
    if v is None or v != v:  # v != v: NaN of any float type
        return "-"
    return f"{100 * v:.{nd}f}{unit}"


def md_cell(text) -> str:
    """``text`` as one markdown table cell: on one line, a ``|`` escaped (a failure reason of another
    tool's predictions.jsonl, a run's name or preset label: either split its row into more columns)."""
    return " ".join(str(text).split()).replace("|", "\\|")


def number_text(v, unit="", nd: int = 2) -> str:
    """``v`` with ``nd`` decimals, ``"-"`` for None; past 10^9 in three digits (another tool's pose at a
    sentinel such as DBL_MAX made a median error of 309 digits)."""
    if v is None:
        return "-"
    return f"{v:.{nd}f}{unit}" if abs(v) < 1e9 else f"{v:.3g}{unit}"


#: what each stage of a search verdict says, in the report's words (bevclassic.diagnosis.STAGES)
_STAGE_TEXT = {"found": "found (within 2 m)", "outside": "the truth outside its search window",
               "declined": "declined (no pose written as ok; the best one found was right, or none was found)",
               "coarse": "lost by the coarse stage (the truth's cell in no block the fine stage searched)",
               "fine": "lost by the fine stage inside a block it searched"}


def _diagnosis_lines(d: Mapping) -> list[str]:
    """Where the misses were lost: the search verdicts' counts (metrics.json ``diagnosis``)."""
    from .diagnosis import FINE_LOSSES, STAGES

    n = d["n"]
    lines = ["## Where the misses were lost", "",
             f"Of {n} samples with a verdict (each compares the run's answer with the truth after the fact; "
             "`bevclassic localize DATASET --id ID --preset RUN`, RUN this run's folder for its configuration, "
             "tells one sample's search loss from its score loss):", "",
             "| stage | samples | share |", "|---|---|---|"]
    for stage in STAGES:
        lines.append(f"| {_STAGE_TEXT[stage]} | {d[stage]} | {pct(d[stage] / n)} |")
        if stage == "fine":
            for loss in FINE_LOSSES:
                k = d["fine_losses"].get(loss, 0)
                if k:
                    lines.append(f"| - {loss} | {k} | {pct(k / n)} |")
    return lines


def render_report(metrics: Mapping, *, config: Mapping, label: str, dataset: str,
                  pictures: Sequence[str] = ()) -> str:
    """The markdown text of report.md."""
    o = metrics["splits"]["overall"]
    lines = [f"# Evaluation: preset `{label}`", "",
             f"- dataset: `{dataset}`",
             f"- samples scored: {metrics['n_samples']} (predicted {metrics['n_predicted']}, "
             f"localized ok {o['n_ok']})"
             + (f"; {metrics['n_unscored']} more without a ground-truth pose: localized (predictions.jsonl), "
                "not scored" if metrics.get("n_unscored") else ""),
             *([f"- changed from preset `{label}`: " + ", ".join(f"`{c}`" for c in metrics["preset_changes"])]
               if metrics.get("preset_changes") else []),
             *([f"- {metrics['foreign_lines']} of the scored lines were in the run folder before its first eval "
                f"(another tool's): scored as they are; preset `{label}` and the stages below are this run's "
                "config, not what wrote them"] if metrics.get("foreign_lines") else []),
             f"- stages: segmenter `{config['segmenter']['name']}`, retriever `{config['retriever']['name']}`, "
             f"aligner `{config['aligner']['name']}`; frames {config['frames']}{_frames_used(metrics, config)}, "
             f"top_k {config['top_k']}",
             "- resolved config: `config.json`; every sample: `predictions.jsonl`; numbers: `metrics.json`",
             "- paper = BEVMapMatch on nuScenes val (learned BEV + learned retrieval); "
             "ours is this run's dataset, so the comparison is indicative only.", ""]
    lines += ["## Coarse localization (grid cells)", ""]
    grid = metrics.get("grid") or {}
    if grid.get("cell_m") is not None:
        lines += [f"Cells of {grid['cell_m']:g} m (dataset.json cell_m); the paper's are 50 m (10 x 10 on a 500 m "
                  "window).", ""]
    elif grid.get("grid_cells") is not None:
        n = grid["grid_cells"]
        lines += [f"Each window cut into {n} x {n} cells{_edges(grid)} (dataset.json grid_cells); "
                  "the paper's: 10 x 10 cells of 50 m on a 500 m window.", ""]
    whole = metrics.get("n_whole_map")
    if whole:
        n = metrics["n_samples"]
        which = "All" if whole == n else f"{whole} of the {n}"
        plot = "there is no robustness plot" if whole == n else "the robustness plot leaves them out"
        lines += [f"{which} samples named no window: searched over their whole map, so without a prior (the "
                  f"paper's searches are 500 m windows around one); {plot}.", ""]
    lines += ["| metric | this run | paper | paper (ground-truth BEV) |", "|---|---|---|---|",
              f"| top-1x1 | {pct(o['top1x1'])} | {PAPER['top1x1']} | {PAPER['top1x1_gt']} |",
              f"| top-3x3 | {pct(o['top3x3'])} | {PAPER['top3x3']} | {PAPER['top3x3_gt']} |", ""]
    lines += ["## Position recall", "",
              "| d (m) | Recall@d | paper | scaled d x 200/30 (m) | scaled recall |",
              "|---|---|---|---|---|"]
    scale = metrics["thresholds"]["scale"]
    for k, v in o["recall_m"].items():
        paper = PAPER.get(f"recall_{k}", "-")
        lines.append(f"| {k} | {pct(v)} | {paper} | {float(k) * scale:.1f} | {pct(o['scaled_recall_m'][k])} |")
    lines += ["", f"Median position error over localized samples: {number_text(o['median_error_m'], ' m')}; "
              f"median heading error: {number_text(o['median_yaw_error_deg'], ' deg')}.", ""]
    lines += ["## Heading recall", "", "| a (deg) | recall |", "|---|---|"]
    for k, v in o["heading_recall_deg"].items():
        lines.append(f"| {k} | {pct(v)} |")
    lines += ["", "## Per context", "",
              "| split | n | top-1x1 | top-3x3 | R@1 m | R@2 m | R@5 m | R@10 m | heading@5 deg | median err |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name in ("day", "night", "rain", "overall"):
        s = metrics["splits"][name]
        if not s["n"]:
            lines.append(f"| {name} | 0 | - | - | - | - | - | - | - | - |")
            continue
        r = s["recall_m"]
        lines.append(f"| {name} | {s['n']} | {pct(s['top1x1'])} | {pct(s['top3x3'])} | {pct(r['1'])} | "
                     f"{pct(r['2'])} | {pct(r['5'])} | {pct(r['10'])} | "
                     f"{pct(s['heading_recall_deg']['5'])} | {number_text(s['median_error_m'], ' m')} |")
    if o.get("integrity"):
        lines += ["", *_integrity_lines(metrics, pictures)]
    if metrics.get("diagnosis"):
        lines += ["", *_diagnosis_lines(metrics["diagnosis"])]
    t = metrics.get("timing") or {}
    if t:
        lines += ["", "## Time", "",
                  f"- mean wall time per sample {1000 * t['mean_time_s']:.0f} ms "
                  f"(median {1000 * t['median_time_s']:.0f} ms); CPU "
                  + ("-" if t.get("mean_cpu_ms") is None else f"{t['mean_cpu_ms']:.0f} ms") + " per sample",
                  "- per stage (mean wall ms): " + ", ".join(f"{k} {v:.0f}" for k, v in
                                                             (t.get("stage_mean_ms") or {}).items())]
        lc = t.get("last_call")
        if lc:
            lines.append(f"- last call: {lc['samples']} samples in {lc['wall_s']:.1f} s with "
                         f"{lc['workers']} worker(s) (shared machine: wall times are noisy)")
    if metrics.get("failures"):
        lines += ["", "## Not localized (ok: false)", "", "| reason | samples |", "|---|---|"]
        # a reason is free text (another tool's predictions.jsonl): a '|' or a newline in it broke the table
        # most common first, at most REASON_ROWS: another tool's reasons may each carry their own numbers
        # ("no match (score 0.1234)"), one table row per declined sample
        ranked = sorted(metrics["failures"].items(), key=lambda kv: (-kv[1], kv[0]))
        lines += [f"| {md_cell(k)} | {v} |" for k, v in ranked[:REASON_ROWS]]
        rest = ranked[REASON_ROWS:]
        if rest:
            lines.append(f"| ... {len(rest)} other reasons (metrics.json failures) | {sum(v for _, v in rest)} |")
    if pictures:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in pictures]
    return "\n".join(lines) + "\n"


def _integrity_lines(metrics: Mapping, pictures: Sequence[str] = ()) -> list[str]:
    """The integrity section: how far the written p_2m can be trusted, per split."""
    from .metrics import P_THRESHOLDS

    shown = [f"`{p}`" for p in ("reliability.png", "coverage_precision.png", "hypotheses.png") if p in pictures]
    plots = f" Plots: {', '.join(shown)}." if shown else ""  # only those written (none with --no-plots)

    ts = [f"{t:g}" for t in P_THRESHOLDS]
    head = ("| split | n with p_2m | ECE | Brier | "
            + " | ".join(f"coverage / precision at p >= {t}" for t in ts) + " | sure and wrong |")
    why = metrics.get("p_2m_uncalibrated")
    lines = ["## Integrity (p_2m not calibrated for this aligner)" if why else "## Integrity (calibrated p_2m)", "",
             *([f"**Not calibrated:** {why}.", ""] if why else []),
             "p_2m is the localizer's probability that its pose is within 2 m of the truth. ECE: "
             "expected calibration error over 10 bins (0 = perfectly calibrated); coverage: fraction "
             "of all samples with p_2m >= t; precision: fraction of those within 2 m; sure and "
             "wrong: p_2m >= 0.9 and more than 10 m off." + plots, "", head,
             "|" + "---|" * (head.count("|") - 1)]
    for name in ("day", "night", "rain", "overall"):
        it = metrics["splits"][name].get("integrity")
        if not it:
            continue
        cells = [f"{pct(it['at'][t]['coverage'])} / {pct(it['at'][t]['precision'])}" for t in ts]
        lines.append(f"| {name} | {it['n_with_p']} | {number_text(it['ece'], nd=3)} | "
                     f"{number_text(it['brier'], nd=3)} | "
                     + " | ".join(cells) + f" | {it['sure_and_wrong']} |")
    overall = metrics["splits"]["overall"]
    o = overall["integrity"]
    declined = overall["n"] - overall["n_ok"]
    if declined:  # a declined line's p_2m is 0 and it is wrong: right by the definitions, and no word on the poses
        lines += ["", f"{declined} of {overall['n']} samples have no pose (declined, or not predicted). A declined "
                  "one carries p_2m 0 and counts as a sure miss that was right to be sure: such samples lower the "
                  "ECE and the Brier score without saying anything about how far the written poses can be "
                  "trusted."]
    lines += ["", f"Hypotheses: {o['with_hypotheses']} samples carry runners-up; for "
              f"{o['misses_in_hypotheses']} samples whose pose is more than 2 m off, one of the "
              "hypotheses is within 2 m of the truth."]
    return lines


def write_report(path: str | Path, metrics: Mapping, *, config: Mapping, label: str, dataset: str,
                 pictures: Sequence[str] = ()) -> Path:
    from ._io import atomic_write_text

    path = Path(path)
    metrics = {**metrics, "grid": run_grid(metrics, dataset)}  # the cells' size, beside the paper's 50 m
    # whole or not at all: a full disk said "No space left on device" without the file, and left a torn report
    atomic_write_text(path, render_report(metrics, config=config, label=label, dataset=dataset, pictures=pictures))
    return path


def run_grid(metrics: Mapping, dataset: str | Path | None) -> dict:
    """metrics.json's ``grid`` with its cells' size (``cell_edge_m``, :meth:`Dataset.grid_record`): as
    recorded, or, for a ``grid_cells`` grid recorded without it, read from ``dataset`` (every sample's
    window) when its dataset.json still cuts the windows as the run recorded (it may have changed
    since, or be gone: then the grid as recorded, without a size)."""
    grid = dict(metrics.get("grid") or {})
    if grid.get("cell_m") is not None:
        grid.setdefault("cell_edge_m", [grid["cell_m"]] * 2)
    if grid.get("grid_cells") is None or grid.get("cell_edge_m") is not None or not dataset:
        return grid
    from .dataset import Dataset

    try:
        record = Dataset(dataset).grid_record()
    except (OSError, ValueError):  # InputError is a ValueError: no dataset there now
        return grid
    return record if record.get("grid_cells") == grid["grid_cells"] else grid


def _edges(grid: Mapping) -> str:
    """`` of 50 m`` (or `` of 20-30 m``, the windows' or the axes' cells differing): a grid's cell edges."""
    edge = grid.get("cell_edge_m")
    if not edge:
        return ""
    lo, hi = (f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}" for v in edge)  # 10 km cells: not "1e+04 m"
    return f" of {lo} m" if lo == hi else f" of {lo}-{hi} m"


def grid_text(grid: Mapping) -> str | None:
    """A run's grid in words (``10 x 10 cells of 50 m (grid_cells)``, ``cells of 100 m (cell_m)``), or
    None when its metrics.json does not record it."""
    if grid.get("cell_m") is not None:
        return f"cells of {grid['cell_m']:g} m (cell_m)"
    if grid.get("grid_cells") is not None:
        return f"{grid['grid_cells']} x {grid['grid_cells']} cells{_edges(grid)} (grid_cells)"
    return None


def _frames_used(metrics: dict, config: dict) -> str:
    """`` (used: 1 frame x 3 samples)`` when samples were localized with fewer frames than set."""
    used = metrics.get("frames_used") or {}
    if not any(int(k) < config.get("frames", 1) for k in used):
        return ""
    return " (used: " + ", ".join(f"{k} frame{'s' if k != '1' else ''} x {n} sample{'s' if n != 1 else ''}"
                                  for k, n in used.items()) + ")"


def load_run(folder: str | Path) -> tuple[dict, dict]:
    """(metrics, config record) of a run folder; errors name the missing file."""
    from ._io import load_json
    from .errors import InputError

    folder = Path(folder)
    if not folder.is_dir():  # "nope/metrics.json: not an eval run folder" of a folder that does not exist
        raise InputError("no such run folder" if not folder.exists() else "is a file, not an eval run folder",
                         file=folder)
    if not (folder / "metrics.json").exists() and (folder / "config.json").is_file() \
            and (folder / "predictions.jsonl").is_file():
        # an eval stopped before scoring (Ctrl-C, a kill) was "not an eval run folder"
        raise InputError("not scored yet: the eval that wrote this run folder stopped before it wrote metrics.json "
                         "(interrupted?); run the same eval command again to finish it (it resumes)",
                         file=folder / "metrics.json")
    out = []
    for name in ("metrics.json", "config.json"):
        p = folder / name
        out.append(load_json(p, what=f"not an eval run folder: {name}"))
        if not isinstance(out[-1], dict):
            raise InputError(f"must be a JSON object, got {type(out[-1]).__name__}", file=p)
    _check_metrics(out[0], folder / "metrics.json")
    unfinished = _unfinished(folder, *out)
    if unfinished:
        raise InputError(f"unfinished: {unfinished}; run the same eval command again to finish it (it resumes)",
                         file=folder)
    if not isinstance(out[1].get("localizer", {}), dict):  # {"localizer": 5}: an AttributeError traceback
        raise InputError(f"must be an object of localizer options, got {out[1]['localizer']!r:.40}",
                         file=folder / "config.json", key="localizer")
    return out[0], out[1]


def _unfinished(folder: Path, metrics: dict, record: dict) -> str:
    """Why the run folder's last eval call did not finish (bevclassic.evaluation's ``call`` ids), or ""."""
    call = record.get("call")
    if isinstance(call, dict) and metrics.get("call") != call.get("id"):
        # config.json is rewritten as a call starts, metrics.json written last as it ends
        return (f"the eval started at {call.get('started', '?')} (config.json) stopped before it wrote its "
                f"metrics.json (the metrics.json and report.md there, if any, are an earlier call's)")
    if not (folder / "report.md").is_file():  # a folder of a version that wrote metrics.json first
        return "metrics.json without report.md: the eval that wrote it stopped before it wrote its report"
    return ""


#: what :func:`compare_table` reads of every split of metrics.json
_SPLIT_KEYS = {"n": None, "top1x1": None, "top3x3": None, "median_error_m": None,
               "recall_m": ("1", "2", "5", "10"), "scaled_recall_m": ("1", "2"),
               "heading_recall_deg": ("1", "3", "5")}


def _check_metrics(m: dict, path: Path) -> None:
    """A metrics.json edited or written by another tool names what it lacks (not a KeyError)."""
    from .errors import InputError
    from .metrics import SPLITS

    def missing(key: str):
        return InputError("missing, or not what eval writes", file=path, key=key)

    def number(value, key: str) -> None:  # a hand-edited "x" was a ValueError traceback in the table
        # a type test, no finite one: the median of two sentinel errors of 1.8e308 m overflows to inf
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise InputError(f"must be a number (or null), got {value!r:.40}", file=path, key=key)

    splits = m.get("splits")
    if not isinstance(splits, dict):
        raise missing("splits")
    for split in SPLITS:
        s = splits.get(split)
        if not isinstance(s, dict):
            raise missing(f"splits.{split}")
        for key, sub in _SPLIT_KEYS.items():
            if key not in s:
                raise missing(f"splits.{split}.{key}")
            for k in sub or ():
                if not isinstance(s[key], dict) or k not in s[key]:
                    raise missing(f"splits.{split}.{key}.{k}")
                number(s[key][k], f"splits.{split}.{key}.{k}")
            if not sub:
                number(s[key], f"splits.{split}.{key}")
        it = s.get("integrity")
        if it:
            at = it.get("at") if isinstance(it, dict) else None
            if not isinstance(at, dict) or not isinstance(at.get("0.9"), dict):
                raise missing(f"splits.{split}.integrity.at.0.9")
            for key, v in (("ece", it.get("ece")), ("sure_and_wrong", it.get("sure_and_wrong")),
                           ("at.0.9.coverage", at["0.9"].get("coverage")),
                           ("at.0.9.precision", at["0.9"].get("precision"))):
                number(v, f"splits.{split}.integrity.{key}")
    timing = m.get("timing")
    if timing is not None:
        number(timing.get("mean_cpu_ms") if isinstance(timing, dict) else timing, "timing.mean_cpu_ms")
        by_split = timing.get("split_mean_cpu_ms")
        if by_split is not None and not isinstance(by_split, dict):
            raise InputError(f"must map splits to numbers, got {by_split!r:.40}", file=path,
                             key="timing.split_mean_cpu_ms")
        for k, v in (by_split or {}).items():
            number(v, f"timing.split_mean_cpu_ms.{k}")
    frames = m.get("frames_used")
    if frames is not None and (not isinstance(frames, dict) or not all(str(k).isdigit() for k in frames)):
        raise InputError("must map frame counts (\"1\", \"2\", ...) to sample counts", file=path, key="frames_used")


def compare_notes(runs: Sequence[tuple[str, dict, dict]]) -> list[str]:
    """What makes the rows of :func:`compare_table` not a paired comparison: runs of different
    datasets (config.json's ``dataset``), or of one dataset with different samples (``limit``); and
    runs on different grids (metrics.json's ``grid``, cells of another size); runs changed from their preset
    (``preset_changes``) or scoring another tool's lines (``foreign_lines``); runs where only some scored samples
    carry a p_2m; and runs whose p_2m is not calibrated (metrics.json's ``p_2m_uncalibrated``)."""
    # by position, not by name: two runs of one name (runs/a/fast, runs/b/fast) were one entry, and a
    # --limit run beside a full one went without the note
    by_ds: dict[str, list[tuple[str, object, object]]] = {}
    for name, m, rec in runs:
        by_ds.setdefault(str(rec.get("dataset", "?")), []).append((name, rec.get("limit"), _covered(m)))
    notes = []
    if len(by_ds) > 1:
        parts = "; ".join(f"{', '.join(n for n, _, _ in named)}: {ds}" for ds, named in by_ds.items())
        notes.append(f"the runs are of different datasets ({parts}): their rows are not a paired comparison")
    for ds, named in by_ds.items():
        # a limit covers the first samples of samples.jsonl: runs that scored as many cover the same ones
        # (a --limit at or past the dataset's size is every sample, not "different samples")
        covered = {c for _, _, c in named}
        differ = len(covered) > 1 if None not in covered else len({limit for _, limit, _ in named}) > 1
        if differ:
            parts = "; ".join(f"{n}: {'all' if v is None else f'limit {v}'}" for n, v, _ in named)
            notes.append(f"the runs of {ds} cover different samples ({parts}): their rows are not a paired "
                         f"comparison")
    # top-1x1 / top-3x3 of 10 x 10 cells of 50 m beside cells of 100 m (or of 20 m) were set side by side
    # without a word: a grid_cells run beside a cell_m one, or runs of windows of different sizes
    grids = [(name, grid_text(run_grid(m, rec.get("dataset")))) for name, m, rec in runs]
    known = [(name, text) for name, text in grids if text is not None]
    if len({text for _, text in known}) > 1:
        parts = "; ".join(f"{name}: {text}" for name, text in known)
        notes.append(f"the runs' top-1x1 / top-3x3 are measured on different grids ({parts}): those columns are "
                     f"not comparable")
    changed = [f"{name}: {', '.join(m['preset_changes'])}" for name, m, _ in runs if m.get("preset_changes")]
    if changed:  # a run with --set beside its plain preset: one preset name in the column, two configs
        notes.append(f"runs changed from their preset ({'; '.join(changed)}): the preset column names the preset "
                     f"they started from")
    taken = [f"{name} ({m['foreign_lines']})" for name, m, _ in runs if m.get("foreign_lines")]
    if taken:  # the preset column names the config of the lines eval localized, not of these
        notes.append(f"lines another tool wrote are scored in {', '.join(taken)}: the preset column does not name "
                     f"what wrote them")
    part = []
    for name, m, _ in runs:  # lines of another tool without p_2m beside this one's: ECE over some, coverage over all
        o = (m.get("splits") or {}).get("overall") or {}
        it, n = o.get("integrity") or {}, o.get("n")
        if isinstance(n, int) and isinstance(it.get("n_with_p"), int) and 0 < it["n_with_p"] < n:
            part.append(f"{name} ({it['n_with_p']} of {n})")
    if part:
        notes.append(f"only some scored samples carry a p_2m in {', '.join(part)}: its ECE is over those, its "
                     f"coverage over all of them")
    raw = [name for name, m, _ in runs if m.get("p_2m_uncalibrated")]
    if raw:  # their ECE and coverage describe a score the p_2m tables were not fitted for
        notes.append(f"the p_2m of {', '.join(raw)} is not calibrated (its aligner lacks the evidence the tables "
                     f"were fitted on): its integrity columns are not comparable")
    return notes


#: the share of a run's CPU per query its map-index builds may take before eval and eval-compare say so
INDEX_SHARE_NOTED = 0.05
#: ... and at least this many ms a query: a cached index's CRC check (0.04 s for 60 MB, once per process and map)
#: spread over a few samples is not the build the note is about
INDEX_MS_NOTED = 20.0


def index_build_ms(m: dict) -> float | None:
    """The mean ms per query a run spent building or loading map indexes (metrics.json
    ``timing.stage_mean_ms.index``: the first query of a map builds its index, or loads the cached file and checks
    its bytes, the next ones view it), when that is at least :data:`INDEX_SHARE_NOTED` of its CPU per query and
    :data:`INDEX_MS_NOTED`; else None (a small index read from the cache costs a few ms)."""
    timing = m.get("timing") or {}
    cpu, index = timing.get("mean_cpu_ms"), (timing.get("stage_mean_ms") or {}).get("index")
    if not (is_finite_number(cpu) and is_finite_number(index)) or cpu <= 0:
        return None
    return float(index) if index >= max(INDEX_SHARE_NOTED * cpu, INDEX_MS_NOTED) else None


def _covered(m: dict) -> int | None:
    """How many samples of its dataset a run's metrics.json covers (scored and unscored), or None."""
    n, u = m.get("n_samples"), m.get("n_unscored", 0)
    ok = all(isinstance(v, int) and not isinstance(v, bool) for v in (n, u))
    return n + u if ok else None


def split_cpu_ms(m: dict, split: str) -> float | None:
    """A run's mean CPU ms per query over ``split``'s samples; a run folder of a version that timed the whole run
    only gives its overall mean for every split (:func:`overall_cpu_only` names such runs)."""
    timing = m.get("timing") or {}
    by_split = timing.get("split_mean_cpu_ms")
    return by_split.get(split) if isinstance(by_split, dict) and split in by_split else timing.get("mean_cpu_ms")


def overall_cpu_only(m: dict, split: str) -> bool:
    """Whether :func:`split_cpu_ms` of ``split`` is the run's overall mean, not the split's own."""
    by_split = (m.get("timing") or {}).get("split_mean_cpu_ms")
    return split != "overall" and not (isinstance(by_split, dict) and split in by_split)


def compare_table(runs: Sequence[tuple[str, dict, dict]], *, split: str = "overall") -> str:
    """One markdown table over several runs: (name, metrics, config record) each.

    Columns: the run, its preset and frames, then every headline metric of ``split``.
    """
    head = ("| run | preset | frames | n | top-1x1 | top-3x3 | R@1 m | R@2 m | R@5 m | R@10 m | "
            "scaled R@1 (6.7 m) | scaled R@2 (13.3 m) | heading@1 | heading@3 | heading@5 | median err | "
            "CPU ms/query |")
    with_p = any(m["splits"][split].get("integrity") for _, m, _ in runs)
    if with_p:
        head += " ECE | cov@0.9 | prec@0.9 | sure & wrong |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, m, rec in runs:
        s = m["splits"][split]
        loc = rec.get("localizer", {})
        r, sr, h = s["recall_m"], s["scaled_recall_m"], s["heading_recall_deg"]
        cpu = split_cpu_ms(m, split)
        frames = loc.get("frames", "-")
        most = max((int(k) for k in (m.get("frames_used") or {})), default=None)
        if isinstance(frames, int) and most is not None and most < frames:
            frames = f"{frames} (used <= {most})"
        lines.append(
            f"| {md_cell(name)} | {md_cell(rec.get('preset', '-'))} | {frames} | {s['n']} | {pct(s['top1x1'])} | "
            f"{pct(s['top3x3'])} | {pct(r['1'])} | {pct(r['2'])} | {pct(r['5'])} | {pct(r['10'])} | "
            f"{pct(sr['1'])} | {pct(sr['2'])} | {pct(h['1'])} | {pct(h['3'])} | {pct(h['5'])} | "
            f"{number_text(s['median_error_m'], ' m')} | {'-' if cpu is None else f'{cpu:.0f}'} |")
        if with_p:
            it = s.get("integrity")
            lines[-1] += (" - | - | - | - |" if not it else
                          f" {number_text(it['ece'], nd=3)} | {pct(it['at']['0.9']['coverage'])} | "
                          f"{pct(it['at']['0.9']['precision'])} | {it['sure_and_wrong']} |")
    return "\n".join(lines) + "\n"

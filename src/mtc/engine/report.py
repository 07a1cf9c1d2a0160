"""What a run prints and writes for people: the config tree, the evaluation table + JSON, and the
precision-recall curves of a 3D cascade (``pr_curves.npz`` / ``pr_curves.png``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from rich.console import Console
from rich.syntax import Syntax
from rich.tree import Tree

from ..evaluation import RepeatedResult, metrics_table
from ..evaluation.tables import segmentation_table
from ..io import atomic_write_text
from .job_status import read_status
from .machine import machine_summary

# The groups shown first in the printed config; the rest follow in their own order.
CONFIG_ORDER = ("data", "cascade", "painter", "proposer", "seg3dto2d", "refiner", "recipe", "trainer", "logger", "callbacks", "paths")


def print_config(cfg: DictConfig, console: Console | None = None) -> None:
    """The composed configuration as a rich tree, one branch per group."""
    console = console or Console()
    tree = Tree("config", guide_style="dim")
    keys = [k for k in CONFIG_ORDER if k in cfg] + [k for k in cfg if k not in CONFIG_ORDER]
    for key in keys:
        branch = tree.add(f"[bold]{key}[/bold]")
        value = cfg[key]
        text = OmegaConf.to_yaml(value, resolve=True) if isinstance(value, DictConfig) else str(value)
        branch.add(Syntax(text.rstrip() or "null", "yaml", theme="ansi_dark", background_color="default"))
    console.print(tree)


def evaluation_tables(result: RepeatedResult, title: str, detection: bool,
                      segmentation_rows: dict[str, tuple[str, ...]] | None = None) -> list:
    """The 3D detection table (per class, AP@0.25/0.50/0.75 and mAP) when the cascade detects, and one
    2D table of every 2D stage's heads (``segmentation_rows``: metric prefix -> the stage's labels)."""
    runs = f"{len(result.seeds)} evaluation(s), seeds {list(result.seeds)}"
    tables = []
    if detection:
        tables.append(metrics_table(result, title=f"{title} — 3D detection, {runs}"))
    by_labels: dict[tuple[str, ...], list[str]] = {}
    for prefix, labels in (segmentation_rows or {}).items():
        by_labels.setdefault(tuple(labels), []).append(prefix)
    for labels, rows in by_labels.items():
        tables.append(segmentation_table(result, rows, labels, title=f"{title} — 2D segmentation mIoU, {runs}"))
    return tables


def write_evaluation_report(result: RepeatedResult, folder: Path, title: str, detection: bool = True,
                            segmentation_rows: dict[str, tuple[str, ...]] | None = None,
                            console: Console | None = None) -> Path:
    """Print the tables (mean ± std over the seeds) and write them: ``table.md`` (all of them),
    ``table.json`` (the 3D table, or the 2D one for a 2D-only cascade), ``segmentation.json`` (the 2D
    table, if any) and ``metrics.json`` (every metric of every run); for a result that carries
    precision-recall curves (:class:`mtc.engine.evaluate.EvaluatedResult`), ``pr_curves.npz`` (IoU 0.25
    and 0.5) and ``pr_curves.png``; for one that carries its first pass's boxes, ``detections.npz``
    (:mod:`mtc.evaluation.saved_detections`)."""
    folder = Path(folder)
    tables = evaluation_tables(result, title, detection, segmentation_rows)
    for table in tables:
        table.print(console)
    atomic_write_text(folder / "table.md", "\n".join(table.to_markdown() for table in tables))
    if tables:
        tables[0].write_json(folder / "table.json")
    if segmentation_rows:
        tables[-1].write_json(folder / "segmentation.json")
    atomic_write_text(folder / "metrics.json", json.dumps(result.to_dict(), indent=2, sort_keys=True, allow_nan=False))
    curves = getattr(result, "curves", None)
    if curves:
        from ..report.curves import draw_pr_curves, save_pr_curves

        class_names = getattr(result, "class_names", ()) or sorted({name for _, name in curves})
        if save_pr_curves(folder / "pr_curves.npz", curves, class_names, seed=getattr(result, "curve_seed", None)):
            draw_pr_curves(curves, class_names, folder / "pr_curves.png",
                           title=f"seed {getattr(result, 'curve_seed', '')}")
    boxes = getattr(result, "detections", None)
    if boxes is not None:
        from ..evaluation.saved_detections import DETECTIONS_FILE, save_detections

        save_detections(folder / DETECTIONS_FILE, boxes.scene_ids, boxes.stages, boxes.ground_truth,
                        getattr(result, "class_names", ()), seed=boxes.seed, split=boxes.split)
    return folder


def report_model_evaluation(model, result: RepeatedResult, folder: Path, title: str) -> Path:
    """:func:`write_evaluation_report` with the tables that fit ``model`` (a CascadeModule)."""
    from ..models.segmenter import PROBABILITY_SOURCES, SegmentationStage

    rows = {f"{name}/{source}": stage.class_names for name, stage in model.stages.items()
            if isinstance(stage, SegmentationStage) for source in PROBABILITY_SOURCES}
    return write_evaluation_report(result, folder, title, detection=model.makes_detections, segmentation_rows=rows)


# The figures the last lines of mtc-train show, when the evaluation has them.
SUMMARY_METRICS = ("AP@0.25", "AP@0.50", "mAP")


def _machine_of(output_dir: Path) -> str | None:
    """The machine line of the run's status.json (:mod:`mtc.engine.machine`), if it has one."""
    try:
        machine = read_status(output_dir).get("machine")
    except (OSError, ValueError):  # no status file, or not a status: the summary goes without the line
        return None
    return machine_summary(machine) if isinstance(machine, dict) else None


# What the summary lists when the run has it: (path in the run folder, label, what it is).
RUN_OUTPUTS = (
    ("checkpoints/last.ckpt", "checkpoint", "every stage's weights; loads with weights_only=True"),
    ("evaluation/table.md", "tables", "+ table.json, metrics.json beside it"),
    ("evaluation/detections.npz", "detections", "every 3D stage's boxes, every scene, the first seed"),
    ("evaluation/figures", "figures", "the paper's Fig. 4 per scene: PNG + PLY"),
    ("evaluation/pictures", "2D pictures", "every 2D head next to the GT"),
    ("painter", "painter run", "the Painter's own run and its painted cache"),
    ("csv", "curves (csv)", "losses and validation figures per epoch"),
)


def _reused_paint(output_dir: Path) -> list[str]:
    """Where a painted cascade's paint came from when the run trained no Painter of its own
    (``painter.ckpt=`` or ``data.painter_cache_dir=``): the summary's Painter lines, else none."""
    config = output_dir / "config.yaml"
    if (output_dir / "painter").exists() or not config.is_file():
        return []
    try:
        cfg = OmegaConf.load(config)
    except Exception:  # a config.yaml that does not parse: the summary goes without these lines
        return []
    cache = OmegaConf.select(cfg, "data.painter_cache_dir")
    if not OmegaConf.select(cfg, "cascade.painter") or not cache:
        return []
    ckpt = OmegaConf.select(cfg, "painter.ckpt")
    lines = [f"  {'painter':<12} {ckpt:<32} (reused: painter.ckpt=)"] if ckpt else []
    return lines + [f"  {'paint cache':<12} {cache}"]


def print_run_summary(output_dir: Path, seconds: float, console: Console | None = None) -> None:
    """The last lines of ``mtc-train``: how long it took, where everything landed, the headline
    figures (mean over the evaluation seeds, in %) and the command that evaluates the checkpoint
    again with the same seeds, which reproduces the table."""
    console = console or Console()
    output_dir = Path(output_dir).resolve()
    checkpoint = output_dir / "checkpoints" / "last.ckpt"
    minutes, rest = divmod(round(seconds), 60)
    lines = [f"[bold]mtc-train finished in {minutes} min {rest:02d} s[/bold]: {output_dir}"]
    metrics = output_dir / "evaluation" / "metrics.json"
    written = json.loads(metrics.read_text()).get("mean", {}) if metrics.is_file() else {}
    mean = {key: math.nan if value is None else value for key, value in written.items()}  # null: NaN
    shown = [key for key in SUMMARY_METRICS if key in mean]
    shown += [key for key in mean if key.endswith("/mIoU") and key.count("/") == 2]  # <stage>/<head>/mIoU
    if shown:
        lines.append("  results      " + ", ".join(f"{key} {mean[key] * 100:.1f}" for key in shown))
    for path, what, description in RUN_OUTPUTS:
        if (output_dir / path).exists():
            lines.append(f"  {what:<12} {path:<32} ({description})")
    lines += _reused_paint(output_dir)
    if checkpoint.is_file():
        lines.append(f"  reproduce    mtc-eval {checkpoint}")
    machine = _machine_of(output_dir)
    if machine:
        lines.append(f"  machine      {machine}")
    console.print("\n".join(lines), highlight=False, soft_wrap=True)

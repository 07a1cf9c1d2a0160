"""The paper's published numbers (``paper_results.yaml``, a copy of shared/reference/) and which of
its tables a sweep reproduces.

Matching is table-driven, in two ways. A job made by a ``conf/experiment`` preset carries
``table: {name, row, base}`` in its configuration (the paper table, the trained model's row there,
and the label of its base evaluation; a variant's label is its name): each :class:`PaperTable`
turns those labels into its row key (``labels``). Otherwise the resolved configuration is reduced
to a few *facets*
(:data:`FACETS`: the cascade, its pipeline as the paper writes it, points per RoI at inference,
the 2D-to-3D fusion of training and test, ...). Each :class:`PaperTable` says which facets identify
one of its rows, which override keys an ablation of it sweeps, and how its section of the YAML
turns into ``{facet values: {column: PaperValue}}``. A report takes the table named by the sweep's
``experiment`` (an alias in its name, e.g. ``table4``) or else the table whose swept keys the sweep
varies and that matches most of its settings (a ``table.name`` in the jobs' configurations comes
first); only the matched rows get paper numbers.

Tables with paper columns: 1 (cascades), 2 (2D-to-3D fusion), 3 (VoteNet schedules vs 3d3d),
4 (points per RoI), 5 (3D-to-2D fusion on/off), 6 (recursions), 8 (first-2D backbone, incl. the
2D-only mIoU: the supplement's "larger initial 2D backbones" table, the seventh table of the paper's
source, named table8 as paper_results.yaml names it). The per-class tables are matched by
:mod:`mtc.report.per_class`. Values are in percent as
published; "best" is the best of 5 trainings, "mean" the average of all 25 evaluations (the
ablations publish only the latter, §4.2).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources
from typing import Any, Callable, Mapping, Sequence

import yaml

__all__ = ["PaperValue", "PaperTable", "PAPER_TABLES", "FACETS", "load_paper_results", "facets", "config_value", "cascade_stages",
           "choose_paper_table", "MIOU", "TRAIN_MIOU"]

# The paper's 2D figure: the mIoU of the last 2D stage (the report's rows hold it under this name).
MIOU = "2D mIoU"
# Table 2's other 2D figure: the training-split mIoU of the head the Refiner fuses in training (89.80
# for dl3, 65.37 for aux), which the report's train / evaluation gap section sets beside its own.
TRAIN_MIOU = "train 2D mIoU"
DETECTION = ("AP@0.25", "AP@0.50", "AP@0.75", "mAP")


@dataclass(frozen=True)
class PaperValue:
    """A published figure in percent: ``best`` of the trainings and/or ``mean`` of all evaluations."""

    best: float | None = None
    mean: float | None = None


@functools.lru_cache(maxsize=1)
def load_paper_results() -> dict:
    """The published numbers (``mtc/report/paper_results.yaml``) as plain containers."""
    text = resources.files(__package__).joinpath("paper_results.yaml").read_text(encoding="utf-8")
    return yaml.safe_load(text)


# ----------------------------------------------------------------------------------------------
# Facets of a resolved configuration


def config_value(config: Mapping, dotted: str, default: Any = None) -> Any:
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    return node


def cascade_stages(config: Mapping) -> list[str]:
    return list(config_value(config, "cascade.stages", []) or [])


def _pipeline(config: Mapping) -> str | None:
    """The cascade as the paper writes it: "3d3d", "3d2d3d", "2d3d", "2d3d2d3d" (+ "2d3d" per extra recursion)."""
    stages = cascade_stages(config)
    if stages == ["painter"]:
        return "2d"
    names = {"proposer": "3d", "seg3dto2d": "2d", "refiner": "3d"}
    if not stages or any(stage not in names for stage in stages):
        return None
    pipeline = "".join(names[stage] for stage in stages)
    if not config_value(config, "cascade.painter", False):
        return pipeline
    return _painted_pipeline(int(config_value(config, "cascade.recursions", 1) or 1), pipeline)


def _refiner_fusion(config: Mapping, key: str) -> str | None:
    if "refiner" not in cascade_stages(config):
        return None
    if config_value(config, "refiner.segmentation_stage") is None:
        return "none"
    return config_value(config, f"refiner.{key}")


def _backbone(config: Mapping) -> str | None:
    """The Painter's backbone ("resnet18"), for cascades that have a first 2D stage."""
    depth = config_value(config, "painter.network.backbone.depth")
    has_painter = config_value(config, "cascade.painter", False) or cascade_stages(config) == ["painter"]
    return f"resnet{depth}" if has_painter and depth is not None else None


def _fusion_3d_to_2d(config: Mapping) -> str | None:
    if "seg3dto2d" not in cascade_stages(config):
        return None
    fused = config_value(config, "seg3dto2d.fusion.mode", "fuse") == "fuse" and \
        config_value(config, "seg3dto2d.fusion.enabled", True) is not False   # enabled=false: zeros
    return "with" if fused else "without"


FACETS: dict[str, Callable[[Mapping], Any]] = {
    "cascade": lambda c: config_value(c, "cascade.name"),
    "pipeline": _pipeline,
    "epochs": lambda c: config_value(c, "trainer.max_epochs"),
    "points_per_roi": lambda c: config_value(c, "refiner.eval_points_per_roi") if "refiner" in cascade_stages(c) else None,
    "fusion_train": lambda c: _refiner_fusion(c, "fusion_train"),
    "fusion_test": lambda c: _refiner_fusion(c, "fusion_test"),
    "fusion_3d_to_2d": _fusion_3d_to_2d,
    "first_2d_backbone": _backbone,
}


def facets(config: Mapping, names: Sequence[str]) -> tuple:
    """The values of the facets ``names`` of a resolved configuration (None where not applicable)."""
    return tuple(FACETS[name](config) for name in names)


# ----------------------------------------------------------------------------------------------
# The tables: how each YAML section becomes {facet values: {column: PaperValue}}


def _table1(section: dict) -> dict:
    return {(name,): {column: PaperValue(best, mean) for column, best, mean
                      in zip(DETECTION, values["best"], values["mean"])}
            for name, values in section.items() if name != "peers"}


def _table2(section: list) -> dict:
    rows = {}
    for row in section:
        values = {MIOU: PaperValue(mean=row["test_miou"]), "mAP": PaperValue(mean=row["map"])}
        if row.get("train_miou") is not None:
            values[TRAIN_MIOU] = PaperValue(mean=row["train_miou"])
        rows[(row["train"], row["test"])] = values
    return rows


def _table3_key(name: str) -> tuple[str, int]:
    """"votenet_180ep" -> ("3d", 180): the cascade and its epochs."""
    cascade, epochs = name.rsplit("_", 1)
    return {"votenet": "3d", "3d3d": "3d3d"}[cascade], int(epochs.removesuffix("ep"))


def _table3(section: dict) -> dict:
    return {_table3_key(name): {"mAP": PaperValue(mean=value)} for name, value in section.items()}


def _miou_map(values: Sequence) -> dict:
    miou, map_ = values
    return {MIOU: PaperValue(mean=miou), "mAP": PaperValue(mean=map_)}


def _table4(section: dict) -> dict:
    return {(cascade, int(points)): _miou_map(values)
            for cascade, by_points in section.items() for points, values in by_points.items()}


def _table5(section: dict) -> dict:
    return {(key,): _miou_map(values) for key, values in section.items()}


def _table6(section: dict) -> dict:
    return {(pipeline,): _miou_map(values) for pipeline, values in section.items()}


def _recursions(evaluation: str | None) -> int:
    """"recursions_2" -> 2 (the base evaluation of a Table 8 row is one pass)."""
    return 1 if evaluation is None else int(evaluation.removeprefix("recursions_"))


def _painted_pipeline(recursions: int, stages: str = "3d2d3d") -> str:
    """The Painter ("2d"), then ``stages``; each recursion after the first repaints the points and
    runs the 3D-2D-3D stages again."""
    return "2d" + stages + "2d3d" * (recursions - 1)


def _table8(section: dict) -> dict:
    rows = {}
    for backbone, values in section.items():
        rows[(backbone, "2d")] = {MIOU: PaperValue(mean=values["initial_miou"])}
        for recursions, figures in enumerate(values["runs"], start=1):
            rows[(backbone, _painted_pipeline(recursions))] = _miou_map(figures)
    return rows


@dataclass(frozen=True)
class PaperTable:
    """One published table: ``section`` of the YAML, the ``facets`` that identify a row, the
    override keys an ablation of it ``sweeps``, name ``aliases`` an experiment preset may carry
    (the first is its ``table.name``), the ``parse`` of its section, and ``labels(row, evaluation)``:
    a preset's ``table.row`` and evaluation label (``table.base`` or the variant's name) as a row key.
    ``evaluated_with``: ``(facet, values it may take)`` pairs of the paper's evaluation settings that
    the row key does not name -- the points per RoI at inference, which moves 3d2d3d's mAP from 31.09
    (512) to 31.46 (2048, Table 4) -- which a configuration matched by its facets must have."""

    section: str
    title: str
    facets: tuple[str, ...]
    sweeps: tuple[str, ...]
    aliases: tuple[str, ...]
    parse: Callable[[Any], dict]
    labels: Callable[[str, str | None], tuple]
    evaluated_with: tuple[tuple[str, tuple], ...] = ()
    decimals: int = 2   # as published: Table 1 one decimal, the ablations two (31.09 against 31.35)

    def rows(self) -> dict[tuple, dict[str, PaperValue]]:
        return self.parse(load_paper_results()[self.section])

    def key(self, config: Mapping, variant: str | None = None) -> tuple | None:
        """The row key of a report row: from the preset's labels when ``table.name`` is this
        table's, else from the configuration's facets."""
        row = config_value(config, "table.row")
        if row is not None and config_value(config, "table.name") == self.aliases[0]:
            try:
                return self.labels(str(row), variant or config_value(config, "table.base"))
            except (ValueError, KeyError):
                return None
        if any(FACETS[name](config) not in values for name, values in self.evaluated_with):
            return None
        return facets(config, self.facets)

    def lookup(self, config: Mapping, variant: str | None = None) -> dict[str, PaperValue] | None:
        return self.rows().get(self.key(config, variant))


# The points per RoI the paper's figures say each table was evaluated with (docs/sunrgbd.md, "Points per
# RoI at inference"): Tables 1, 5, 6 and 8 repeat Table 4's 2048-point figures, Tables 2 and 3 its 512 ones.
POINTS_PER_ROI = "points_per_roi"
AT_2048 = ((POINTS_PER_ROI, (2048,)),)
AT_512 = ((POINTS_PER_ROI, (512,)),)

PAPER_TABLES: tuple[PaperTable, ...] = (
    PaperTable("table1_sota", "Table 1: the cascades on SUN RGB-D", ("cascade",), ("cascade",),
               ("table1", "sota", "cascades"), _table1, lambda row, evaluation: (evaluation or row,), AT_2048,
               decimals=1),
    PaperTable("table2_head_fusion", "Table 2: 2D-to-3D fusion (train / test)", ("fusion_train", "fusion_test"),
               ("refiner.fusion_train", "refiner.fusion_test", "refiner.segmentation_stage"),
               ("table2", "head_fusion", "fusion_2d"), _table2, lambda row, evaluation: (row, evaluation or row),
               AT_512),
    PaperTable("table3_3d_baseline", "Table 3: VoteNet schedules vs 3d3d", ("cascade", "epochs"),
               ("trainer.max_epochs", "cascade"), ("table3", "baseline", "schedule"), _table3,
               lambda row, evaluation: _table3_key(row), ((POINTS_PER_ROI, (None, 512)),)),   # VoteNet: no Refiner
    PaperTable("table4_points_per_roi", "Table 4: points per RoI at inference", ("cascade", "points_per_roi"),
               ("refiner.eval_points_per_roi",), ("table4", "points_per_roi"), _table4,
               lambda row, evaluation: (row, int(evaluation))),
    PaperTable("table5_3d_to_2d_fusion", "Table 5: 3D-to-2D fusion", ("fusion_3d_to_2d",),
               ("seg3dto2d.fusion.mode",), ("table5", "3d_to_2d", "fusion_3d"), _table5,
               lambda row, evaluation: ("with" if row == "fuse" else "without",), AT_2048),
    PaperTable("table6_recursion", "Table 6: recursions", ("pipeline",), ("cascade.recursions", "cascade"),
               ("table6", "recursion"), _table6, lambda row, evaluation: (evaluation or row,), AT_2048),
    PaperTable("table8_first_2d_backbone", "Table 8: first 2D backbone", ("first_2d_backbone", "pipeline"),
               ("painter/backbone", "painter.network.backbone.depth"), ("table8", "backbone"), _table8,
               lambda row, evaluation: (row, _painted_pipeline(_recursions(evaluation))),
               ((POINTS_PER_ROI, (None, 2048)),)),   # the 2D-only row has no Refiner
)


def choose_paper_table(rows: Sequence[tuple[Mapping, str | None]], varied_keys: Sequence[str] = (),
                       experiment: str | None = None) -> PaperTable | None:
    """The published table a sweep reproduces, or None.

    ``rows``: ``(resolved configuration, variant name or None)`` of each report row (variant
    overrides applied); ``varied_keys``: the override keys that differ between rows; ``experiment``:
    the preset's name. Among the tables that match a row: the one the configurations name
    (``table.name``), then one an alias of which is in the experiment name, then one that sweeps a
    varied key, then the one matching most rows (earlier tables on ties).
    """
    names = {config_value(config, "table.name") for config, _ in rows}
    scored = []
    for order, table in enumerate(PAPER_TABLES):
        matched = sum(table.lookup(config, variant) is not None for config, variant in rows)
        if not matched:
            continue
        named = table.aliases[0] in names or \
            bool(experiment) and any(alias in experiment.lower() for alias in table.aliases)
        swept = any(key in varied_keys for key in table.sweeps)
        scored.append(((named, swept, matched, -order), table))
    return max(scored, key=lambda item: item[0])[1] if scored else None

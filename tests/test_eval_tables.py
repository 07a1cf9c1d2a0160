"""Result tables: the paper's column order, values in the right cells, markdown/JSON/rich, atomic writes."""

from __future__ import annotations

import importlib.util
import io
import json
import os
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from mtc.data.classes import CLASS_NAMES
from mtc.evaluation import (PAPER_CLASS_ORDER, evaluate_detections, evaluate_repeated, methods_table,
                            metrics_table, paper_tables)
from mtc.evaluation import tables

_spec = importlib.util.spec_from_file_location(
    "bench_evaluation", Path(__file__).resolve().parents[1] / "scripts" / "bench_evaluation.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def result():
    return evaluate_detections(*bench.synthetic_set(30, predictions=40, seed=2))


def test_columns_follow_the_paper(result):
    assert PAPER_CLASS_ORDER == tuple(sorted(CLASS_NAMES))
    table = metrics_table(result)
    assert table.columns == ("Bathtub", "Bed", "Bookshelf", "Chair", "Desk", "Dresser", "Nightstand", "Sofa",
                             "Table", "Toilet", "Overall")
    assert table.rows == ("AP@0.25", "AP@0.50", "AP@0.75", "mAP (AP.25:.95)")


def test_other_thresholds_get_their_own_rows_and_a_map_row_that_names_them():
    """eval.iou_thresholds=[0.5,0.6]: the table shows those, not empty AP@0.25 / AP@0.75 rows under a
    mAP row that claims 0.25:0.95."""
    result = evaluate_detections(*bench.synthetic_set(12, predictions=20, seed=3), iou_thresholds=(0.5, 0.6))
    table = metrics_table(result)
    assert table.rows == ("AP@0.50", "AP@0.60", "mAP (AP@0.50, 0.60)")
    cells = table.formatted()
    assert cells[1][-1] == f"{100 * result.ap_at(0.6):.1f}" and cells[2][-1] == f"{100 * result.map:.1f}"
    assert metrics_table(evaluate_detections(*bench.synthetic_set(4, predictions=8, seed=3))).rows[-1] == \
        "mAP (AP.25:.95)"


def test_cells_hold_the_right_values(result):
    table = metrics_table(result)
    cells = table.formatted()
    sofa = PAPER_CLASS_ORDER.index("sofa")
    assert cells[1][sofa] == f"{100 * result.ap_at(0.5, 'sofa'):.1f}"
    assert cells[3][PAPER_CLASS_ORDER.index("bed")] == f"{100 * result.class_map[CLASS_NAMES.index('bed')]:.1f}"
    assert cells[0][-1] == f"{100 * result.ap_at(0.25):.1f}"
    assert cells[3][-1] == f"{100 * result.map:.1f}"


def test_methods_table_is_one_of_tables_9_to_12_and_accepts_mean_std(result):
    repeated = evaluate_repeated(
        lambda seed: evaluate_detections(*bench.synthetic_set(8, predictions=20, seed=seed)).to_flat_dict(),
        seeds=(0, 1))
    tables_ = paper_tables({"Ours": result, "Ours (2 evals)": repeated})
    assert [t.columns[-1] for t in tables_] == ["AP@0.25", "AP@0.50", "AP@0.75", "mAP (AP.25:.95)"]
    mean_std = tables_[0].formatted()[1][-1]
    assert mean_std == f"{100 * repeated.mean['AP@0.25']:.1f} ± {100 * repeated.std['AP@0.25']:.1f}"
    assert tables_[3].rows == ("Ours", "Ours (2 evals)")
    flat = {"AP@0.50/bed": 0.5, "AP@0.50": 0.25}  # a plain dict; missing cells show "-"
    row = methods_table({"x": flat}, "AP@0.5").formatted()[0]
    assert row[PAPER_CLASS_ORDER.index("bed")] == "50.0" and row[0] == "-" and row[-1] == "25.0"
    with pytest.raises(ValueError, match="unknown table metric"):
        methods_table({"x": flat}, "AR@0.5")


def test_methods_table_mAP_column_names_the_thresholds_it_averages(result):
    other = evaluate_detections(*bench.synthetic_set(12, predictions=20, seed=3), iou_thresholds=(0.5, 0.6))
    table = methods_table({"x": other}, "mAP")
    assert table.columns[-1] == "mAP (AP@0.50, 0.60)" and table.formatted()[0][-1] == f"{100 * other.map:.1f}"
    assert methods_table({"x": result}, "mAP").columns[-1] == "mAP (AP.25:.95)"
    with pytest.raises(ValueError, match=r"different IoU thresholds: x: 0.50, 0.60; y: 0.25, 0.30"):
        methods_table({"x": other, "y": result}, "mAP")
    assert methods_table({"x": other, "y": result}, "AP@0.5").columns[-1] == "AP@0.50"


def test_markdown_json_and_rich_output(result, tmp_path):
    table = metrics_table(result, title="Synthetic")
    markdown = table.to_markdown()
    lines = markdown.strip().splitlines()
    assert lines[0] == "**Synthetic**" and lines[2].startswith("| Metric | Bathtub | Bed |")
    assert len(lines) == 4 + 4 and all(line.count("|") == 13 for line in lines[2:])
    written = table.write_json(tmp_path / "out" / "table.json")
    data = json.loads(written.read_text())
    assert data["rows"][0]["name"] == "AP@0.25"
    assert data["rows"][0]["values"]["Sofa"]["mean"] == pytest.approx(result.ap_at(0.25, "sofa"))
    assert data["rows"][0]["values"]["Sofa"]["std"] is None
    nan_table = metrics_table({"mAP": float("nan")})
    strict = json.loads(json.dumps(nan_table.to_json_dict(), allow_nan=False))
    assert strict["rows"][3]["values"]["Overall"]["mean"] is None
    assert table.write_markdown(tmp_path / "table.md").read_text() == markdown
    buffer = io.StringIO()
    table.print(Console(file=buffer, width=200))
    text = buffer.getvalue()
    assert "Nightstand" in text and f"{100 * result.map:.1f}" in text


def test_writes_are_atomic(tmp_path, monkeypatch):
    target = tmp_path / "table.md"
    target.write_text("old contents\n")

    def failing_replace(src, dst):
        raise OSError("disk full")

    import mtc.io

    monkeypatch.setattr(mtc.io.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        tables.atomic_write_text(target, "new contents\n")
    assert target.read_text() == "old contents\n"
    assert os.listdir(tmp_path) == ["table.md"]  # no temporary file left behind
    monkeypatch.undo()
    tables.atomic_write_text(target, "new contents\n")
    assert target.read_text() == "new contents\n" and os.listdir(tmp_path) == ["table.md"]


@pytest.mark.parametrize("hard_links", [True, False])
def test_an_exclusive_write_creates_the_file_only_where_none_is(tmp_path, monkeypatch, hard_links):
    """Two first paintings of one folder both found no meta.json, and the second's replaced the
    first's: an exclusive write leaves an existing file as it is and says so (on a file system
    without hard links too, by a check before the rename)."""
    import mtc.io
    from mtc.io import atomic_write

    if not hard_links:
        monkeypatch.setattr(mtc.io.os, "link", lambda *args: (_ for _ in ()).throw(PermissionError(1, "no links")))
    target = tmp_path / "meta.json"
    with atomic_write(target, "w", encoding="utf-8", exclusive=True) as stream:
        stream.write("first")
    with pytest.raises(FileExistsError):
        with atomic_write(target, "w", encoding="utf-8", exclusive=True) as stream:
            stream.write("second")
    assert target.read_text() == "first" and os.listdir(tmp_path) == ["meta.json"]  # no temporary file left


def test_bad_result_type():
    with pytest.raises(ValueError, match="DetectionResult, a RepeatedResult or a dict"):
        metrics_table(np.zeros(3))

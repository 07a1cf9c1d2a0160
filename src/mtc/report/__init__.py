"""Sweep reports (``mtc-report SWEEP_DIR``): every job of a Hydra multirun gathered into the paper's
table layout, with the published numbers beside them, training curves and precision-recall plots.

* :func:`load_sweep` -- the jobs of a multirun folder (:mod:`mtc.report.sweep`).
* :func:`build_rows` -- settings and their statistics: best training, all evaluations (:mod:`.stats`).
* :func:`choose_paper_table`, :data:`PAPER_TABLES` -- the published table a sweep matches (:mod:`.paper`).
* :func:`report_table` -- the rows as a :class:`~mtc.evaluation.tables.ResultTable` (:mod:`.table`).
* :func:`make_report` -- all of it written to ``<sweep>/report/`` (:mod:`.writer`).
* :func:`save_pr_curves`, :func:`draw_pr_curves`, :func:`read_training_curves` (:mod:`.curves`).
"""

from .curves import draw_pr_curves, load_pr_curves, read_training_curves, save_pr_curves, write_training_curves
from .paper import PAPER_TABLES, PaperTable, PaperValue, choose_paper_table, load_paper_results
from .stats import DEFAULT_IGNORED_KEYS, Row, build_rows, group_jobs, headline_key, segmentation_keys
from .sweep import Job, Sweep, SweepError, Variant, load_job, load_sweep
from .table import report_table
from .writer import Report, make_report, write_report

__all__ = [
    "draw_pr_curves", "load_pr_curves", "read_training_curves", "save_pr_curves", "write_training_curves",
    "PAPER_TABLES", "PaperTable", "PaperValue", "choose_paper_table", "load_paper_results",
    "DEFAULT_IGNORED_KEYS", "Row", "build_rows", "group_jobs", "headline_key", "segmentation_keys",
    "Job", "Sweep", "SweepError", "Variant", "load_job", "load_sweep", "report_table",
    "Report", "make_report", "write_report",
]

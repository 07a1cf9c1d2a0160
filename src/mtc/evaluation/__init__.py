"""Evaluation: SUN RGB-D 3D detection AP (VoteNet / MMDetection3D protocol), 2D segmentation IoU,
their torchmetrics wrappers, repeated evaluation over sampling seeds, and the paper's tables.

* :func:`evaluate_detections` -- AP/recall per class and IoU threshold, the paper's mAP.
* :func:`confusion_matrix`, :func:`segmentation_iou`, :func:`evaluate_segmentation` -- 2D mIoU.
* :class:`DetectionAP`, :class:`SegmentationIoU` -- the same as torchmetrics Metrics (DDP-safe).
* :func:`evaluate_repeated` -- mean ± std over point-sampling seeds (the paper's 5 evaluations).
* :func:`save_detections`, :func:`load_detections` -- an evaluation pass's boxes (``detections.npz``).
* :func:`metrics_table`, :func:`methods_table`, :func:`paper_tables` -- Tables 9-12 layout.
"""

from .detection import (
    MAP_IOU_THRESHOLDS,
    PAPER_IOU_THRESHOLDS,
    DetectionResult,
    EvaluationInputError,
    PRCurve,
    evaluate_detections,
    scene_keys,
    threshold_key,
    voc_ap,
)
from .metrics import DetectionAP, SegmentationIoU
from .repeated import PAPER_EVALUATION_SEEDS, RepeatedResult, evaluate_repeated, summarize_runs
from .saved_detections import SavedDetections, load_detections, save_detections
from .segmentation import SegmentationResult, confusion_matrix, evaluate_segmentation, label_map, segmentation_iou
from .tables import (
    PAPER_CLASS_ORDER,
    Cell,
    ResultTable,
    atomic_write_text,
    metrics_table,
    methods_table,
    paper_tables,
)

__all__ = [
    "MAP_IOU_THRESHOLDS", "PAPER_IOU_THRESHOLDS", "DetectionResult", "EvaluationInputError", "PRCurve",
    "evaluate_detections", "scene_keys", "threshold_key", "voc_ap", "DetectionAP", "SegmentationIoU",
    "PAPER_EVALUATION_SEEDS", "RepeatedResult", "evaluate_repeated", "summarize_runs",
    "SavedDetections", "load_detections", "save_detections",
    "SegmentationResult", "confusion_matrix", "evaluate_segmentation", "label_map", "segmentation_iou",
    "PAPER_CLASS_ORDER", "Cell", "ResultTable", "atomic_write_text", "metrics_table",
    "methods_table", "paper_tables",
]

"""``mtc-data preview``: image | 2D GT mask | 3D GT boxes projected as wireframes, for one scene."""

from __future__ import annotations

import numpy as np

from ..data.classes import CLASS_NAMES
from ..data.seg_gt import seg_gt_from_boxes
from ..data.sunrgbd import Scene
from .draw import colorize_segmentation, draw_boxes_3d, draw_legend, hstack_panels


def render_scene_preview(scene: Scene) -> np.ndarray:
    """The three panels of a scene with a colour legend, as one RGB image."""
    mask = seg_gt_from_boxes(scene.points, scene.pixels, scene.boxes, scene.labels, scene.height, scene.width)
    boxes_panel = draw_boxes_3d(scene.image, scene.boxes, scene.labels, scene.calib.Rtilt, scene.calib.K)
    present = sorted({int(label) + 1 for label in scene.labels})
    counts = ", ".join(f"{(scene.labels == k).sum()} {CLASS_NAMES[k]}" for k in sorted(set(scene.labels.tolist())))
    return hstack_panels(
        [scene.image, colorize_segmentation(mask), boxes_panel, draw_legend(scene.height, [0] + present)],
        titles=[f"scene {scene.scene_id}: image", "2D GT from 3D boxes (white: ignore)",
                f"3D GT boxes ({counts or 'none'})", "legend"],
    )

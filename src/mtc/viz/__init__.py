"""Pictures people look at: segmentation maps, projected 3D boxes, side-by-side panels."""

from .draw import (
    SEG_PALETTE,
    colorize_segmentation,
    draw_boxes_3d,
    draw_legend,
    hstack_panels,
    save_png,
)

__all__ = ["SEG_PALETTE", "colorize_segmentation", "draw_boxes_3d", "draw_legend", "hstack_panels", "save_png"]

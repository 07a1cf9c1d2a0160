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

# The per-scene segmentation pictures import the 2D stages (and so Lightning, seconds of start-up);
# they load on first use so that `mtc-data preview`, which needs only the drawing primitives, stays quick.
_SEGMENTATION_EXPORTS = ("denormalize_rgb", "segmentation_panels", "batch_segmentation_pictures",
                         "write_segmentation_pictures")
__all__ += list(_SEGMENTATION_EXPORTS)


def __getattr__(name: str):
    if name in _SEGMENTATION_EXPORTS:
        from . import segmentation

        return getattr(segmentation, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

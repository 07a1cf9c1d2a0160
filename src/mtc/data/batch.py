"""The batch contract: the one dictionary that flows from the DataModule through every stage.

Stages of the cascade (Painter, Proposer, Seg3Dto2D, Refiner) each read the keys they need and
write the keys they add, so a cascade is an ordered list of stages over one ``dict``. This module
names the keys the *data* produces; the stages document the keys they add next to their code.

``B`` batch size, ``N`` points per scene, ``H x W`` the padded image size, ``M`` the most GT boxes
of any scene of the batch.

==========================  ======================  ==============================================
key                         shape, dtype            meaning
==========================  ======================  ==============================================
``points``                  (B, N, 4 + P) float32   augmented upright-depth xyz, height above the
                                                    floor (z - 1st percentile of z), then P
                                                    painted class probabilities (P = 0 unpainted)
``point_pixels``            (B, N, 2) float32       each point's pixel (u, v), 0-based, in the
                                                    augmented (resized, padded) image; exact:
                                                    ``depth_to_pixel(points, calib_Rtilt, calib_K)``
``image``                   (B, 4, H, W) float32    RGB ImageNet-normalised, then depth / max_depth
                                                    clipped to [0, 1]; zero in the padding
``image_valid``             (B, H, W) bool          True inside the scene's image, False in padding
``image_size``              (B, 2) int64            (H, W) of each scene's image before padding
``seg_gt``                  (B, H, W) int64         0 background, 1..10 the classes, 255 ignore
                                                    (overlaps, no depth, padding)
``gt_boxes``                (B, M, 7) float32       augmented GT boxes, box convention of
                                                    :mod:`mtc.geometry.boxes`; zeros in padding
``gt_labels``               (B, M) int64            class indices, -1 in padding
``gt_valid``                (B, M) bool             True for real boxes
``calib_Rtilt``             (B, 3, 3) float32       augmented Rtilt: upright (augmented) = Rtilt @ tilted
``calib_K``                 (B, 3, 3) float32       augmented K (image resize folded in)
``scene_id``                list[str] (B)           six-digit scene ids
==========================  ======================  ==============================================

The augmentation folds every change of the points (flip, rotation, scale) into ``calib_Rtilt`` and
every change of the image (resize) into ``calib_K``, so projecting any point of the augmented scene
-- a proposal's corner as much as a sampled point -- lands where it belongs in the augmented image.
"""

from __future__ import annotations

POINTS = "points"
POINT_PIXELS = "point_pixels"
IMAGE = "image"
IMAGE_VALID = "image_valid"
IMAGE_SIZE = "image_size"
SEG_GT = "seg_gt"
GT_BOXES = "gt_boxes"
GT_LABELS = "gt_labels"
GT_VALID = "gt_valid"
CALIB_RTILT = "calib_Rtilt"
CALIB_K = "calib_K"
SCENE_ID = "scene_id"

DATA_KEYS = (POINTS, POINT_PIXELS, IMAGE, IMAGE_VALID, IMAGE_SIZE, SEG_GT, GT_BOXES, GT_LABELS, GT_VALID,
             CALIB_RTILT, CALIB_K, SCENE_ID)

# Channels of ``points`` before any painted ones.
POINT_XYZ = slice(0, 3)
POINT_HEIGHT = 3
POINT_BASE_CHANNELS = 4

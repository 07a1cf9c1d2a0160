"""The 10 SUN RGB-D classes that are evaluated, in VoteNet's label order, and their mean sizes.

Detection labels are indices into ``CLASS_NAMES`` (0..9). Segmentation labels shift them by one
so that 0 is background: ``SEG_BACKGROUND = 0``, class ``k`` is ``k + 1``, and ``SEG_IGNORE``
(255) marks pixels the loss and the metric skip.
"""

from __future__ import annotations

import numpy as np

CLASS_NAMES: tuple[str, ...] = (
    "bed", "table", "sofa", "chair", "toilet", "desk", "dresser", "night_stand", "bookshelf", "bathtub",
)
NUM_CLASSES = len(CLASS_NAMES)
CLASS_TO_INDEX = {name: index for index, name in enumerate(CLASS_NAMES)}

# Full sizes (dx along the heading, dy across, dz up) in metres per class, VoteNet's size-class
# anchors (its type_mean_size, the medians over SUN RGB-D v2 train, not means), as MMDetection3D uses them.
MEAN_SIZES = np.array([
    [2.114256, 1.620300, 0.927272],  # bed
    [0.791118, 1.279516, 0.718182],  # table
    [0.923508, 1.867419, 0.845495],  # sofa
    [0.591958, 0.552978, 0.827272],  # chair
    [0.699104, 0.454178, 0.756250],  # toilet
    [0.695190, 1.346299, 0.736364],  # desk
    [0.528526, 1.002642, 1.172878],  # dresser
    [0.500618, 0.632163, 0.683424],  # night_stand
    [0.404671, 1.071108, 1.688889],  # bookshelf
    [0.765840, 1.398258, 0.472728],  # bathtub
], dtype=np.float64)

SEG_BACKGROUND = 0
SEG_IGNORE = 255
NUM_SEG_CLASSES = NUM_CLASSES + 1  # background + the 10 classes
SEG_CLASS_NAMES: tuple[str, ...] = ("background",) + CLASS_NAMES

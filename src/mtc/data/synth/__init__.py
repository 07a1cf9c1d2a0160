"""Procedural synthetic SUN RGB-D: rooms of furniture rendered to RGB-D scenes in the real layout.

``generate_dataset(OUT, num_train, num_val, seed)`` writes ``OUT`` exactly as the
``sunrgbd_trainval`` extraction lays out the real data (``image/``, ``depth/``, ``calib/``,
``label/``, ``label_v1/``, ``train_data_idx.txt``, ``val_data_idx.txt``), so that
:class:`mtc.data.sunrgbd.SUNRGBDReader` is what reads it; ``generate_scene`` makes one scene in
memory.

A scene (see the submodules):

* :mod:`.rooms` -- a room (floor, walls, ceiling) around a tilted camera (``Rtilt != I``, SUN
  RGB-D-like focal length scaled to the image width), 2-8 objects of the 10 classes and 0-3
  distractors (``lamp``, ``box``, ``ottoman``: written to the labels, skipped by the reader),
  standing on the floor, inside the room, never interpenetrating (exact separating-axis test).
* :mod:`.objects` -- every object built from parts (bed = base + mattress + pillows + headboard,
  table/desk = top + 4 legs, chair = seat + back + legs, sofa = base + back + arms + cushions,
  bookshelf = sides + top + shelves + books with see-through gaps, dresser/night stand = carcass
  + drawer fronts + handles, toilet = tank + pedestal + bowl + lid, bathtub = basin walls), full
  sizes ``MEAN_SIZES x U[0.8, 1.2]`` per axis.
* :mod:`.render` -- per-pixel ray casting against the parts and the room (z-buffered, vectorised).
* :mod:`.appearance` -- per-class palettes, solid textures, Lambert + fill shading, colour
  jitter, random lighting, exposure, white balance, vignetting and image noise.
* :mod:`.sensor` -- depth noise growing with distance and missing-depth holes.
* the labels -- each object's box with 3 cm of annotation slack on the sides and the top
  (``scene.LABEL_SLACK``), so that the noisy points of its faces stay inside it.

Shape twins: ``table``/``desk`` and ``dresser``/``night_stand`` share size distribution, part
builder and placement prior and differ only in appearance (table: wood; desk: laminate on metal
legs; dresser: painted; night stand: dark wood), so geometry alone cannot tell them apart and
the image measurably helps -- as the MTC-RCNN paper finds on real data.

Deterministic: training scene ``i`` of seed ``s`` comes from ``SeedSequence(s, spawn_key=(i,))``,
validation scene ``j`` from a stream of its own (``scene.SPLIT_STREAMS``), and the files are
byte-identical whatever ``num_workers`` is.
"""

from .objects import DISTRACTOR_NAMES, SHAPE_TWINS
from .scene import SynthObject, SynthScene, generate_scene, scene_rng
from .writer import generate_dataset, label_line

__all__ = ["DISTRACTOR_NAMES", "SHAPE_TWINS", "SynthObject", "SynthScene", "generate_dataset", "generate_scene",
           "label_line", "scene_rng"]

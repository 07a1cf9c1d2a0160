"""Seeds of named random streams, derived from a run's seed (one rule for every stream of mtc)."""

from __future__ import annotations

import numpy as np


def stream_seed(seed: int, *keys: int) -> int:
    """A 63-bit seed for the stream ``keys`` of a run seeded with ``seed``: ``SeedSequence`` mixes
    them, so streams of neighbouring keys (rank 1 and 2, pass 0 and 1) are unrelated."""
    entropy = [int(seed) & 0xFFFFFFFFFFFFFFFF, *(int(key) for key in keys)]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> 1)

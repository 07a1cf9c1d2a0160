"""The one rule for a count in a setting or an argument (points per box, recursions, scenes, folds):
a Python or numpy integer, never a bool, at least some minimum.

A bool is an ``int`` to Python, so ``isinstance(value, int)`` alone lets ``cascade.recursions=true``
through as 1; a numpy integer is not an ``int``, so the same test refuses a count taken from an
array. The counts of mtc's settings and public functions are checked with :func:`is_whole_number`
(or :func:`whole_number`, for a plain ValueError); each caller still raises the error of its layer
(a ValueError, a ConfigError, a UsageError, a DataError naming the file).
"""

from __future__ import annotations

import numpy as np


def is_whole_number(value, minimum: int = 0) -> bool:
    """Whether ``value`` is a Python or numpy integer (not a bool) >= ``minimum``."""
    return (not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))
            and bool(value >= minimum))


def whole_number(value, name: str, minimum: int = 1) -> int:
    """``value`` as an ``int``, or a ValueError ``"<name> must be an integer >= <minimum>, got <value>"``."""
    if not is_whole_number(value, minimum):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)

"""The bounds of the settings the command line, the batch script and the scene settings share
(operators/properties.py builds its properties from these), and the check that refuses a value
past them with one line: Blender would clamp it without a word, and the core would fail later
(an empty texture) or run something other than asked."""
from __future__ import annotations

import math

from .errors import InputError

TEXTURE_SIZE = (8, 4096)  # texels per side
DIRECTION_RES = (8, 256)  # octahedral side, a multiple of 4
EPOCHS = (1, 10000)
CORE = (0, 256)  # the lobe core's and the sun core's directions
BUDGET = (1, 4096)  # floats per texel of the compressed methods


def check(option: str, value: int, bounds: tuple, multiple: int = 1) -> int:
    """`value` if it lies within `bounds` (and is a multiple of `multiple`), else InputError naming
    `option` (e.g. "--texture-size") and what to use."""
    lo, hi = bounds
    if not lo <= value <= hi or value % multiple:
        what = f"a multiple of {multiple} from {lo} to {hi}" if multiple > 1 else f"{lo} to {hi}"
        raise InputError(f"{option} {value}: use {what}")
    return value


def finite3(option: str, values, what: str = "angles in radians") -> tuple:
    """Three finite numbers (Euler angles, a position), else InputError in one line."""
    values = tuple(float(a) for a in values)
    if len(values) != 3 or not all(math.isfinite(a) for a in values):
        raise InputError(f"{option} {' '.join(map(str, values))}: give three finite {what}")
    return values

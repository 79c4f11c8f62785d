"""Arrays typed as what they hold where the stubs cannot tell.

OpenCV's stubs type every image it returns as ``MatLike`` (an array of any integer or float
dtype), and numpy's stubs promote float32 arithmetic to float64; the calls here keep the
input's dtype or name the output's, so these only tell the type checker what the array holds
(no copy, no conversion at run time).
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from numpy.typing import NDArray


def u8(image: Any) -> NDArray[np.uint8]:
    """An 8-bit array (an image OpenCV returned)."""
    return cast(NDArray[np.uint8], image)


def f32(image: Any) -> NDArray[np.float32]:
    """A 32-bit float array."""
    return cast(NDArray[np.float32], image)


def i16(image: Any) -> NDArray[np.int16]:
    """A 16-bit signed array."""
    return cast(NDArray[np.int16], image)

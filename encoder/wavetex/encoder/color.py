"""The opponent color transform of the format (``color_transform = "opponent"``).

Channels 0-2 of an RGB(A) source are stored as opponent colors, alpha unchanged::

    Y = (R + G + B) / 3,   C1 = (R - B) / 2,   C2 = (R - 2G + B) / 3     (OPPONENT)
    R = Y + C1 + C2/2,     G = Y - C2,         B = Y - C1 + C2/2         (OPPONENT_INVERSE)

The columns (1, 1, 1), (1, 0, -1), (1/2, -1, 1/2) of the inverse are orthogonal, so a unit
error in Y, C1, C2 costs exactly 3, 2 and 1.5 in squared RGB error
(:data:`OPPONENT_WEIGHTS`, the squared column norms): error targets stay exact.

:func:`to_opponent` (the encoder) and :func:`from_opponent` (every decoder, after its
walk) are an inverse pair. The ONNX graph and the GLSL sampler take the same
:data:`OPPONENT_INVERSE` as a constant (a MatMul; the ``WT_OPPONENT_INVERSE`` mat3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

OPPONENT = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0, -0.5], [1 / 3, -2 / 3, 1 / 3]], np.float32)
OPPONENT_INVERSE = np.array([[1, 1, 0.5], [1, 0, -1], [1, -1, 0.5]], np.float32)
# Squared RGB error of a unit error in Y, C1, C2 (and alpha): the inverse's squared columns
OPPONENT_WEIGHTS = (3.0, 2.0, 1.5, 1.0)


def to_opponent(values: NDArray[np.float32]) -> NDArray[np.float32]:
    """RGB(A) ``(..., C)`` -> opponent colors, in place (alpha untouched); inverse:
    :func:`from_opponent`."""
    flat = values.reshape(-1, values.shape[-1])  # one 2D product, not one per row
    flat[:, :3] = flat[:, :3] @ OPPONENT.T
    return values


def from_opponent(values: NDArray[np.float32]) -> NDArray[np.float32]:
    """Opponent colors ``(..., C)`` -> RGB(A), in place when possible (alpha untouched);
    inverse: :func:`to_opponent`."""
    flat = values.reshape(-1, values.shape[-1])  # one 2D product, not one per row
    flat[:, :3] = flat[:, :3] @ OPPONENT_INVERSE.T
    return values

"""A compiled tree walk (numba), used by :func:`wavetex.encoder.decoder.sample` when the
``fast`` extra is installed. It performs the very walk of ``decoder._texel_values`` (the
numpy reference it is tested against), one point at a time, so it needs no temporaries
and stops early where a walk enters the zero group."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.haar import sign_matrix

try:
    import numba
except ImportError:  # the fast path is optional
    _numba_found = False
else:
    _numba_found = True


def _walk(texels, base, roots_shape, coeffs, pointer, signs, shift, out):  # noqa: ANN001
    dims, channels = texels.shape[1], out.shape[1]
    z, d = signs.shape
    for p in numba.prange(texels.shape[0]):
        root = 0
        for axis in range(dims):
            root = root * roots_shape[axis] + (texels[p, axis] >> shift)
        for c in range(channels):
            out[p, c] = base[root, c]
        node = z + root
        for i in range(shift):
            q = 0
            for axis in range(dims):
                q = 2 * q + ((texels[p, axis] >> (shift - 1 - i)) & 1)
            for c in range(channels):
                acc = np.float32(0)
                for j in range(d):
                    acc += coeffs[node, c * d + j] * signs[q, j]
                out[p, c] += acc
            if i + 1 < shift:
                node = pointer[node]
                if node == 0:
                    break  # the zero group: nothing below adds anything
                node += q


_compiled: Any = (
    numba.njit(parallel=True, cache=True, nogil=True)(_walk) if _numba_found else None
)  # a numba dispatcher


def walk_texels(
    texels: NDArray[np.int64],
    base: NDArray[np.float32],
    coeffs: NDArray[np.float32],
    pointer: NDArray[np.int64],
    shift: int,
) -> NDArray[np.float32] | None:
    """Values ``(m, C)`` at integer texels ``(m, n)`` of level b + ``shift``, walking from
    the base level ``base`` ``(*S[b], C)``; None when numba is not installed."""
    if _compiled is None:
        return None
    dims, channels = texels.shape[1], base.shape[-1]
    out = np.empty((texels.shape[0], channels), np.float32)
    flat_base = np.ascontiguousarray(base.reshape(-1, channels), dtype=np.float32)
    roots_shape = np.array(base.shape[:-1], np.int64)
    signs = sign_matrix(dims)
    _compiled(
        np.ascontiguousarray(texels), flat_base, roots_shape, coeffs, pointer, signs, shift, out
    )
    return out

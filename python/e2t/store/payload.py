"""What is written for one session (`SessionPayload`: arrays and attributes), and the
rounding of its float32 tendon outputs. The store writes a payload; it does not know
how one is computed from a tendon result (`e2t.convert.payload`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from e2t.store.layout import DEFAULT_LAYOUT

DEFAULT_KEEP_BITS = 16
"""Mantissa bits kept in the float32 tendon outputs (23 = all of float32)."""


def round_mantissa(x: np.ndarray, keep_bits: int) -> np.ndarray:
    """float32 copy of x with the mantissa rounded (to nearest, ties to even) to
    `keep_bits` bits; relative error at most 2**-(keep_bits+1). NaN and inf kept."""
    y = np.array(x, dtype=np.float32, copy=True, order="C")
    if keep_bits >= 23:
        return y
    if keep_bits < 1:
        raise ValueError("keep_bits must be in 1..23")
    drop = np.uint32(23 - keep_bits)
    b = y.view(np.uint32)
    finite = np.isfinite(y)
    half = np.uint32((1 << (23 - keep_bits - 1)) - 1)
    mask = np.uint32((0xFFFFFFFF >> int(drop)) << int(drop))
    r = (b + half + ((b >> drop) & np.uint32(1))) & mask
    b[finite] = r[finite]
    return y


@dataclass
class SessionPayload:
    """Everything written for one session: arrays by path inside the session group, and
    the e2t attributes of the session and tendon groups."""

    name: str
    arrays: dict[str, np.ndarray]
    attrs: dict
    tendon_attrs: dict
    layout: str = DEFAULT_LAYOUT

    @property
    def nbytes(self) -> int:
        """Bytes of the session's arrays, uncompressed."""
        return sum(a.nbytes for a in self.arrays.values())

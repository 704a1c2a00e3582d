"""Smallest-three (de)quantization with a bit count per quaternion: each row equals the call
with its own bit count alone, bit for bit (also across the blocks of QUAT_BLOCK)."""

import numpy as np
import pytest

from geoanim.core import quaternion as qm
from geoanim.format import quantize as qz


@pytest.mark.parametrize("block", [qz.QUAT_BLOCK, 7])
def test_per_row_bits_equal_the_calls_per_bit_count(monkeypatch, block):
    monkeypatch.setattr(qz, "QUAT_BLOCK", block)
    rng = np.random.default_rng(4)
    q = qm.from_rotvec(rng.normal(size=(60, 3)) * 2.0) * rng.choice([-1.0, 1.0], size=(60, 1))
    bits = rng.integers(4, 32, size=60)
    idx, codes = qz.quantize_quaternions(q, bits)
    back = qz.dequantize_quaternions(idx, codes, bits)
    for b in np.unique(bits):
        sel = bits == b
        i1, c1 = qz.quantize_quaternions(q[sel], int(b))
        assert np.array_equal(idx[sel], i1) and np.array_equal(codes[sel], c1)
        assert idx.dtype == i1.dtype and codes.dtype == c1.dtype
        d1 = qz.dequantize_quaternions(i1, c1, int(b))
        assert np.array_equal(back[sel].view(np.uint64), d1.view(np.uint64))
    with pytest.raises(ValueError):
        qz.quantize_quaternions(q, bits[:5])

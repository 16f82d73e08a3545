"""CRCs used by the protocols, bit-serial over numpy bit arrays (bits MSB first, values 0/1).

* ``crc5_gen2``: EPC Gen2 Query CRC-5, polynomial x^5 + x^3 + 1, preset 0b01001.
* ``crc16_gen2``: EPC Gen2 CRC-16 (CCITT 0x1021, preset 0xFFFF, transmitted as ones' complement).
  ``crc16_gen2_ok(bits_with_crc)`` checks a received frame: the register over data + CRC
  leaves the residue 0x1D0F.
* ``crc16_ccitt_false``: CRC-16/CCITT-FALSE (0x1021, init 0xFFFF, no final xor), used by the
  ``fsk-v1`` sensor packet.

Bit-serial is fine here: these run on decoded bits (tens to hundreds per packet), never at
the IQ rate. ``crc16_table`` gives a bytewise variant for long byte strings.
"""

from typing import Sequence

import numpy as np


def _bits(bits: Sequence[int]) -> np.ndarray:
    b = np.asarray(bits, dtype=np.uint8).ravel()
    if b.size and b.max() > 1:
        raise ValueError("bits must be 0 or 1")
    return b


def crc_register(bits: Sequence[int], poly: int, width: int, preset: int) -> int:
    """Run a MSB-first CRC shift register of ``width`` bits over ``bits``; return the register."""
    reg = preset
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    for bit in _bits(bits).tolist():
        fb = ((reg & top) != 0) ^ bit
        reg = (reg << 1) & mask
        if fb:
            reg ^= poly
    return reg


def int_to_bits(value: int, n: int) -> np.ndarray:
    """``value`` as ``n`` bits, MSB first (uint8 array)."""
    return np.array([(value >> (n - 1 - i)) & 1 for i in range(n)], dtype=np.uint8)


def bits_to_int(bits: Sequence[int]) -> int:
    """MSB-first bits -> int."""
    v = 0
    for b in _bits(bits).tolist():
        v = (v << 1) | b
    return v


def crc5_gen2(bits: Sequence[int]) -> int:
    """Gen2 CRC-5 over the first 17 bits of a Query (returns the 5-bit value to append)."""
    return crc_register(bits, poly=0b01001, width=5, preset=0b01001)


def crc16_gen2(bits: Sequence[int]) -> int:
    """Gen2 CRC-16 to transmit after ``bits``: ones' complement of the CCITT register."""
    return crc_register(bits, poly=0x1021, width=16, preset=0xFFFF) ^ 0xFFFF


def crc16_gen2_ok(bits_with_crc: Sequence[int]) -> bool:
    """True when a received Gen2 frame (data followed by its 16 CRC bits) checks (residue 0x1D0F)."""
    b = _bits(bits_with_crc)
    if b.size < 16:
        return False
    return crc_register(b, poly=0x1021, width=16, preset=0xFFFF) == 0x1D0F


def crc16_ccitt_false(bits: Sequence[int]) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no final xor) over MSB-first ``bits``."""
    return crc_register(bits, poly=0x1021, width=16, preset=0xFFFF)

/* Gen2 CRC-16 check (dsp.gen2.crc.crc16_gen2_ok): CCITT polynomial 0x1021, preset 0xFFFF,
 * bits in transmission order (one bit per byte, LSB used); the register over the payload and
 * its ones'-complemented CRC leaves the residue 0x1D0F. Static function only.
 */
#ifndef CRC16_H
#define CRC16_H

#include <stdint.h>

/* 1 when the first n bits (payload + CRC-16) check, else 0 (also below 16 bits) */
static int crc16_ok(const uint8_t *bits, int64_t n)
{
    if (n < 16)
        return 0;
    unsigned reg = 0xFFFF;
    for (int64_t i = 0; i < n; i++) {
        unsigned fb = ((reg >> 15) & 1u) ^ (bits[i] & 1u);
        reg = (reg << 1) & 0xFFFFu;
        if (fb)
            reg ^= 0x1021u;
    }
    return reg == 0x1D0F;
}

#endif

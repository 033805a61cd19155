/*
 * mwov_e2e.h -- end-to-end protection of mwov CAN frames (HAND-WRITTEN, not generated).
 *
 * Every mwov frame ends with a CRC-8 SAE J1850 byte (poly 0x1D, init 0xFF, xorout 0xFF; check value
 * of "123456789" is 0x4B) computed, AUTOSAR E2E profile 1 style, over the 11-bit CAN ID as 2
 * little-endian bytes followed by all payload bytes except the CRC byte. Every frame also carries a
 * 4-bit rolling counter (position per message, see mwov.dbc); use mwov_e2e_check() on receive.
 *
 * Pack with the generated mwov_<msg>_pack() (CRC field 0), then mwov_e2e_protect() fills the CRC.
 */
#ifndef MWOV_E2E_H
#define MWOV_E2E_H

#ifdef __cplusplus
extern "C" {
#endif

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* Plain CRC-8 SAE J1850 of len bytes. */
uint8_t mwov_crc8_j1850(const uint8_t *data, size_t len);

/* Frame CRC: CRC-8 J1850 over can_id (2 bytes, little-endian) then payload[0..len-1]. */
uint8_t mwov_e2e_crc(uint16_t can_id, const uint8_t *payload, size_t len);

/* Write the frame CRC into frame[dlc-1]. Returns 0, or -1 if dlc is 0 or > 8. */
int mwov_e2e_protect(uint16_t can_id, uint8_t *frame, size_t dlc);

/* True if frame[dlc-1] is the CRC of can_id and frame[0..dlc-2]. */
bool mwov_e2e_crc_ok(uint16_t can_id, const uint8_t *frame, size_t dlc);

enum mwov_e2e_status {
    MWOV_E2E_OK = 0,      /* accept (possibly after a counter jump, see skipped) */
    MWOV_E2E_BAD_CRC = 1, /* reject: corrupted or sent under another ID */
    MWOV_E2E_STALE = 2,   /* reject: same counter as the last accepted frame (repeated) */
    MWOV_E2E_OUT_OF_ORDER = 3 /* reject: counter 8..15 behind/ahead (a late frame); see re-sync */
};

#define MWOV_E2E_MAX_DELTA 7u /* largest accepted counter jump (AUTOSAR MaxDeltaCounter) */

/* Receiver state, one per received CAN ID. Zero-initialise (or call mwov_e2e_rx_init). */
struct mwov_e2e_rx {
    uint8_t last_counter;
    bool has_last;
    uint8_t rejected_counter; /* counter of the last out-of-order frame, for re-sync */
    bool has_rejected;
    uint32_t skipped; /* frames inferred lost from counter jumps (saturating) */
};

void mwov_e2e_rx_init(struct mwov_e2e_rx *rx);

/*
 * Check one received frame of the right DLC whose 4-bit counter (already unpacked) is `counter`.
 * CRC mismatch -> BAD_CRC (state unchanged); counter == last accepted -> STALE; a jump k (mod 16) of
 * 1..7 -> OK and k-1 is added to rx->skipped; 8..15 -> OUT_OF_ORDER, unless the counter follows the
 * last out-of-order one by 1 (a new sequence after an outage or a reset: accepted). The first frame
 * is accepted without a skip. Same rules as mwov_hil/protocol/e2e.py.
 */
enum mwov_e2e_status mwov_e2e_check(struct mwov_e2e_rx *rx, uint16_t can_id, const uint8_t *frame,
                                    size_t dlc, uint8_t counter);

#ifdef __cplusplus
}
#endif

#endif /* MWOV_E2E_H */

/*
 * mwov_e2e.c -- end-to-end protection of mwov CAN frames (HAND-WRITTEN, not generated).
 * See mwov_e2e.h. Bitwise CRC (no table): 8 shifts per byte is ~70 cycles/byte on a Cortex-M4,
 * about 0.6 us per 7-byte frame at 100 MHz; use a 256-byte table if that matters.
 */
#include "mwov_e2e.h"

#define MWOV_CRC8_POLY 0x1Du
#define MWOV_CRC8_INIT 0xFFu
#define MWOV_CRC8_XOROUT 0xFFu

static uint8_t crc8_update(uint8_t crc, uint8_t byte)
{
    unsigned int i;
    unsigned int r = (unsigned int)(crc ^ byte);

    for (i = 0u; i < 8u; i++) {
        r = ((r & 0x80u) != 0u) ? ((r << 1) ^ MWOV_CRC8_POLY) : (r << 1);
    }
    return (uint8_t)(r & 0xFFu);
}

uint8_t mwov_crc8_j1850(const uint8_t *data, size_t len)
{
    uint8_t crc = MWOV_CRC8_INIT;
    size_t i;

    for (i = 0u; i < len; i++) {
        crc = crc8_update(crc, data[i]);
    }
    return (uint8_t)(crc ^ MWOV_CRC8_XOROUT);
}

uint8_t mwov_e2e_crc(uint16_t can_id, const uint8_t *payload, size_t len)
{
    uint8_t crc = MWOV_CRC8_INIT;
    size_t i;

    crc = crc8_update(crc, (uint8_t)(can_id & 0xFFu));
    crc = crc8_update(crc, (uint8_t)((can_id >> 8) & 0xFFu));
    for (i = 0u; i < len; i++) {
        crc = crc8_update(crc, payload[i]);
    }
    return (uint8_t)(crc ^ MWOV_CRC8_XOROUT);
}

int mwov_e2e_protect(uint16_t can_id, uint8_t *frame, size_t dlc)
{
    if ((dlc == 0u) || (dlc > 8u)) {
        return -1;
    }
    frame[dlc - 1u] = mwov_e2e_crc(can_id, frame, dlc - 1u);
    return 0;
}

bool mwov_e2e_crc_ok(uint16_t can_id, const uint8_t *frame, size_t dlc)
{
    if ((dlc == 0u) || (dlc > 8u)) {
        return false;
    }
    return frame[dlc - 1u] == mwov_e2e_crc(can_id, frame, dlc - 1u);
}

void mwov_e2e_rx_init(struct mwov_e2e_rx *rx)
{
    rx->last_counter = 0u;
    rx->has_last = false;
    rx->rejected_counter = 0u;
    rx->has_rejected = false;
    rx->skipped = 0u;
}

enum mwov_e2e_status mwov_e2e_check(struct mwov_e2e_rx *rx, uint16_t can_id, const uint8_t *frame,
                                    size_t dlc, uint8_t counter)
{
    uint8_t jump;

    if (!mwov_e2e_crc_ok(can_id, frame, dlc)) {
        return MWOV_E2E_BAD_CRC;
    }
    counter &= 0x0Fu;
    if (rx->has_last) {
        jump = (uint8_t)((counter - rx->last_counter) & 0x0Fu);
        if (jump == 0u) {
            return MWOV_E2E_STALE;
        }
        if (jump > MWOV_E2E_MAX_DELTA) {
            if (!rx->has_rejected || (((counter - rx->rejected_counter) & 0x0Fu) != 1u)) {
                rx->rejected_counter = counter;
                rx->has_rejected = true;
                return MWOV_E2E_OUT_OF_ORDER;
            }
            /* two consecutive counters outside the window: a new sequence */
        } else if ((jump > 1u) && (rx->skipped <= (UINT32_MAX - 15u))) {
            rx->skipped += (uint32_t)(jump - 1u);
        }
    }
    rx->has_rejected = false;
    rx->last_counter = counter;
    rx->has_last = true;
    return MWOV_E2E_OK;
}

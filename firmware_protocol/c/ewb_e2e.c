/**
 * @file ewb_e2e.c
 * @brief E2E protection of the EWB CAN protocol (see ewb_e2e.h).
 */
#include "ewb_e2e.h"

uint8_t ewb_e2e_crc8_update(uint8_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    int bit;

    for (i = 0; i < len; i++) {
        crc ^= data[i];
        for (bit = 0; bit < 8; bit++) {
            if ((crc & 0x80u) != 0u) {
                crc = (uint8_t)((crc << 1) ^ EWB_E2E_CRC8_POLY);
            } else {
                crc = (uint8_t)(crc << 1);
            }
        }
    }

    return crc;
}

uint8_t ewb_e2e_crc(uint16_t data_id, const uint8_t *data, size_t len, size_t crc_offset)
{
    uint8_t id[2];
    uint8_t crc = EWB_E2E_CRC8_INIT;

    id[0] = (uint8_t)(data_id & 0xFFu);
    id[1] = (uint8_t)(data_id >> 8);
    crc = ewb_e2e_crc8_update(crc, id, 2u);
    if (crc_offset < len) {
        crc = ewb_e2e_crc8_update(crc, data, crc_offset);
        crc = ewb_e2e_crc8_update(crc, &data[crc_offset + 1u], len - crc_offset - 1u);
    } else {
        crc = ewb_e2e_crc8_update(crc, data, len);
    }

    return (uint8_t)(crc ^ EWB_E2E_CRC8_XOR_OUT);
}

void ewb_e2e_protect(uint8_t *data, size_t len, uint16_t data_id, size_t crc_offset)
{
    if (crc_offset < len) {
        data[crc_offset] = ewb_e2e_crc(data_id, data, len, crc_offset);
    }
}

bool ewb_e2e_check(const uint8_t *data, size_t len, uint16_t data_id, size_t crc_offset)
{
    return (crc_offset < len) && (data[crc_offset] == ewb_e2e_crc(data_id, data, len, crc_offset));
}

uint8_t ewb_e2e_next_counter(uint8_t counter)
{
    return (uint8_t)((counter + 1u) % EWB_E2E_COUNTER_MODULUS);
}

void ewb_e2e_counter_init(ewb_e2e_counter_checker_t *checker)
{
    checker->last = 0u;
    checker->valid = false;
}

ewb_e2e_counter_status_t ewb_e2e_counter_check(ewb_e2e_counter_checker_t *checker,
                                               uint8_t counter, uint8_t *lost_p)
{
    uint8_t delta;

    counter &= 0x0Fu;
    if (lost_p != NULL) {
        *lost_p = 0u;
    }
    if (!checker->valid) {
        checker->valid = true;
        checker->last = counter;
        return EWB_E2E_COUNTER_INITIAL;
    }
    delta = (uint8_t)((counter - checker->last) & 0x0Fu);
    if (delta == 0u) {
        return EWB_E2E_COUNTER_REPEATED;
    }
    checker->last = counter;
    if (delta == 1u) {
        return EWB_E2E_COUNTER_OK;
    }
    if (lost_p != NULL) {
        *lost_p = (uint8_t)(delta - 1u);
    }
    return EWB_E2E_COUNTER_JUMP;
}

/**
 * @file ewb_e2e.h
 * @brief E2E protection of the EWB CAN protocol (hand-written, not generated).
 *
 * AUTOSAR E2E Profile 1 style, as documented in ../ewb.dbc:
 *  - CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final XOR 0xFF, not reflected)
 *    over the 16-bit data ID (= CAN ID, low byte then high byte) followed by
 *    all payload bytes except the CRC byte.
 *  - 4-bit alive counter, +1 per transmission, modulo 16 (0..15 all valid).
 *
 * Layout (CRC byte index, counter position) per frame: see ewb_protocol.h
 * (generated from the DBC by gen_c_extras.py).
 *
 * Transmit:  msg.xxx_counter = ctr; n = ewb_xxx_pack(buf, &msg, len);
 *            ewb_e2e_protect(buf, n, EWB_XXX_FRAME_ID, EWB_XXX_CRC_BYTE);
 *            ctr = ewb_e2e_next_counter(ctr);
 * Receive:   if (!ewb_e2e_check(buf, n, id, EWB_XXX_CRC_BYTE)) -> bad CRC;
 *            ewb_xxx_unpack(...); ewb_e2e_counter_check(&chk, msg.xxx_counter, &lost);
 */
#ifndef EWB_E2E_H
#define EWB_E2E_H

#include <stdint.h>
#include <stddef.h>
#include <stdbool.h>

#ifdef __cplusplus
extern "C" {
#endif

#define EWB_E2E_CRC8_POLY (0x1Du)
#define EWB_E2E_CRC8_INIT (0xFFu)
#define EWB_E2E_CRC8_XOR_OUT (0xFFu)
#define EWB_E2E_COUNTER_MODULUS (16u)

/** Plain CRC-8 SAE J1850 update (no init / final XOR applied). */
uint8_t ewb_e2e_crc8_update(uint8_t crc, const uint8_t *data, size_t len);

/** E2E CRC of a frame: data ID lo, hi, then data[0..len) except data[crc_offset]. */
uint8_t ewb_e2e_crc(uint16_t data_id, const uint8_t *data, size_t len, size_t crc_offset);

/** Write the E2E CRC into data[crc_offset] (the counter must already be packed). */
void ewb_e2e_protect(uint8_t *data, size_t len, uint16_t data_id, size_t crc_offset);

/** true if data[crc_offset] holds the correct E2E CRC. */
bool ewb_e2e_check(const uint8_t *data, size_t len, uint16_t data_id, size_t crc_offset);

/** Next alive counter value (mod 16). */
uint8_t ewb_e2e_next_counter(uint8_t counter);

typedef enum {
    EWB_E2E_COUNTER_INITIAL = 0, /**< first frame after init: nothing to compare */
    EWB_E2E_COUNTER_OK = 1,      /**< advanced by exactly one */
    EWB_E2E_COUNTER_REPEATED = 2,/**< same value again: replayed / stale frame */
    EWB_E2E_COUNTER_JUMP = 3     /**< advanced by 2..15: (delta - 1) frames lost */
} ewb_e2e_counter_status_t;

typedef struct {
    uint8_t last;
    bool valid;
} ewb_e2e_counter_checker_t;

void ewb_e2e_counter_init(ewb_e2e_counter_checker_t *checker);

/** Classify a received counter; on JUMP *lost_p (if not NULL) gets the number of lost frames. */
ewb_e2e_counter_status_t ewb_e2e_counter_check(ewb_e2e_counter_checker_t *checker,
                                               uint8_t counter, uint8_t *lost_p);

#ifdef __cplusplus
}
#endif

#endif /* EWB_E2E_H */

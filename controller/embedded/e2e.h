/*
 * AUTOSAR E2E Profile 1 (variant 1A) as the DBC's E2E_* attributes lay it down and
 * hil/protocol/e2e.py implements it: CRC-8 SAE J1850 (0x1D, start 0x00, no final
 * XOR) over the data ID's low byte, high byte, then bytes 1..7; a counter 0..14 in
 * the low nibble of byte 1 (15 invalid), checked with Profile 1's delta rule.
 */
#ifndef KH_E2E_H
#define KH_E2E_H

#include <stdint.h>

#define KH_E2E_COUNTER_MAX 14
#define KH_E2E_COUNTER_MODULUS 15

/* Verdicts of a received counter (hil.protocol.e2e.Verdict). */
enum {
    KH_E2E_INITIAL = 0,
    KH_E2E_OK = 1,
    KH_E2E_OK_SOME_LOST = 2,
    KH_E2E_REPEATED = 3,
    KH_E2E_WRONG_SEQUENCE = 4,
    KH_E2E_INVALID = 5
};

/* The counter state of one received frame ID (CounterMonitor). */
typedef struct {
    int32_t max_delta;
    int32_t allowed;
    int32_t last; /* -1 before the first frame */
} kh_counter_monitor;

uint8_t kh_e2e_seed(uint16_t data_id);
uint8_t kh_e2e_crc(uint8_t seed, const uint8_t data[8]);
void kh_monitor_init(kh_counter_monitor *m, int32_t max_delta);
void kh_monitor_reset(kh_counter_monitor *m);
/* The verdict of `counter`; *lost: frames lost before it. */
int32_t kh_monitor_check(kh_counter_monitor *m, int32_t counter, int32_t *lost);
int kh_verdict_accepted(int32_t verdict);
/* Fill byte 0 (CRC) and the counter nibble of byte 1 of an outgoing frame. */
void kh_e2e_protect(uint8_t seed, uint8_t counter, uint8_t data[8]);

#endif

/* E2E Profile 1: the CRC table, the data-ID seed and the counter monitor. */
#include "e2e.h"

static uint8_t crc_step(uint8_t crc, uint8_t byte)
{
    uint8_t c = (uint8_t)(crc ^ byte);
    int i;
    for (i = 0; i < 8; i++) {
        c = (uint8_t)((c & 0x80u) ? (((unsigned)c << 1) ^ 0x1Du) : ((unsigned)c << 1));
    }
    return c;
}

static uint8_t table[256];
static int table_ready;

static void make_table(void)
{
    int b;
    for (b = 0; b < 256; b++) {
        table[b] = crc_step(0, (uint8_t)b);
    }
    table_ready = 1;
}

uint8_t kh_e2e_seed(uint16_t data_id)
{
    if (!table_ready) {
        make_table();
    }
    return table[table[0x00u ^ (data_id & 0xFFu)] ^ (data_id >> 8)];
}

uint8_t kh_e2e_crc(uint8_t seed, const uint8_t data[8])
{
    uint8_t crc = seed;
    int i;
    if (!table_ready) {
        make_table();
    }
    for (i = 1; i < 8; i++) {
        crc = table[crc ^ data[i]];
    }
    return crc; /* P01: no final XOR */
}

void kh_e2e_protect(uint8_t seed, uint8_t counter, uint8_t data[8])
{
    data[1] = (uint8_t)((data[1] & 0xF0u) | (counter & 0x0Fu));
    data[0] = kh_e2e_crc(seed, data);
}

void kh_monitor_init(kh_counter_monitor *m, int32_t max_delta)
{
    m->max_delta = max_delta;
    kh_monitor_reset(m);
}

void kh_monitor_reset(kh_counter_monitor *m)
{
    m->allowed = m->max_delta;
    m->last = -1;
}

int32_t kh_monitor_check(kh_counter_monitor *m, int32_t counter, int32_t *lost)
{
    int32_t delta, allowed;
    *lost = 0;
    if (counter < 0 || counter > KH_E2E_COUNTER_MAX) {
        return KH_E2E_INVALID;
    }
    if (m->last < 0) {
        m->last = counter;
        return KH_E2E_INITIAL;
    }
    delta = ((counter - m->last) % KH_E2E_COUNTER_MODULUS + KH_E2E_COUNTER_MODULUS) %
            KH_E2E_COUNTER_MODULUS;
    if (delta == 0) {
        m->allowed = m->allowed + 1 < KH_E2E_COUNTER_MAX ? m->allowed + 1 : KH_E2E_COUNTER_MAX;
        return KH_E2E_REPEATED;
    }
    allowed = m->allowed;
    m->allowed = m->max_delta;
    m->last = counter;
    *lost = delta - 1;
    if (delta == 1) {
        return KH_E2E_OK;
    }
    if (delta <= allowed) {
        return KH_E2E_OK_SOME_LOST;
    }
    return KH_E2E_WRONG_SEQUENCE;
}

int kh_verdict_accepted(int32_t verdict)
{
    return verdict == KH_E2E_INITIAL || verdict == KH_E2E_OK || verdict == KH_E2E_OK_SOME_LOST;
}

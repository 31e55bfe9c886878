/* The E2E receive side (see e2e_sm.h; the specification is hil/protocol/e2e_sm.py). */
#include "e2e_sm.h"

#include <string.h>

#define COUNTER_MAX 14
#define MODULUS 15

void kh_e2e_rx_init(kh_e2e_rx *r, const kh_e2e_cfg *cfg)
{
    memset(r, 0, sizeof *r);
    r->cfg = *cfg;
    kh_e2e_rx_reset(r);
}

void kh_e2e_rx_reset(kh_e2e_rx *r)
{
    r->last = -1;
    r->max_delta = r->cfg.max_delta_counter_init;
    r->nnr = r->sync = r->lost = 0;
    r->has_t_last = 0;
    r->t_last = 0.0;
    r->state = KH_SM_NODATA;
    r->ok = r->error = r->n = r->head = 0;
}

int32_t kh_e2e_profile_status(int32_t p01)
{
    switch (p01) {
    case KH_P01_OK:
    case KH_P01_OKSOMELOST: return KH_PS_OK;
    case KH_P01_WRONGCRC:
    case KH_P01_BADCOUNTER: return KH_PS_ERROR;
    case KH_P01_REPEATED:
    case KH_P01_EARLY: return KH_PS_REPEATED; /* EARLY never reaches the state machine */
    case KH_P01_NONEWDATA: return KH_PS_NONEWDATA;
    default: return KH_PS_WRONGSEQUENCE; /* WRONGSEQUENCE, SYNC, INITIAL */
    }
}

static void widen(kh_e2e_rx *r)
{
    r->max_delta = r->max_delta + 1 < COUNTER_MAX ? r->max_delta + 1 : COUNTER_MAX;
}

static int32_t min14(int32_t v) { return v < COUNTER_MAX ? v : COUNTER_MAX; }

static int32_t p01_counter(kh_e2e_rx *r, int32_t counter);

/* The counter check with the arrival-time check before it: t_last follows the frames
 * in sequence with the reference (INITIAL, OK, OKSOMELOST, SYNC), and any frame that
 * arrives before it (a wall-clock step backwards). */
static int32_t p01_check(kh_e2e_rx *r, int32_t counter, double t)
{
    int32_t status;
    int stepped_back = 0;
    if (counter < 0 || counter > COUNTER_MAX) {
        widen(r);
        return KH_P01_BADCOUNTER;
    }
    if (t > 0) {
        if (r->has_t_last && t - r->t_last >= 0 && t - r->t_last < r->cfg.min_gap_s) {
            return KH_P01_EARLY;
        }
        stepped_back = r->has_t_last && t < r->t_last;
    }
    status = p01_counter(r, counter);
    if (t > 0 && (status == KH_P01_INITIAL || status == KH_P01_OK ||
                  status == KH_P01_OKSOMELOST || status == KH_P01_SYNC || stepped_back)) {
        r->t_last = t;
        r->has_t_last = 1;
    }
    return status;
}

static int32_t p01_counter(kh_e2e_rx *r, int32_t counter)
{
    const kh_e2e_cfg *c = &r->cfg;
    int32_t delta, status;
    if (r->last < 0) {
        r->last = counter;
        r->max_delta = c->max_delta_counter_init;
        return KH_P01_INITIAL;
    }
    delta = ((counter - r->last) % MODULUS + MODULUS) % MODULUS;
    if (delta == 0) {
        r->nnr = min14(r->nnr + 1);
        widen(r);
        return KH_P01_REPEATED;
    }
    if (delta > r->max_delta) {
        r->nnr = 0;
        r->sync = c->sync_counter_init;
        r->last = counter;
        r->max_delta = c->max_delta_counter_init;
        return KH_P01_WRONGSEQUENCE;
    }
    r->max_delta = c->max_delta_counter_init;
    r->last = counter;
    r->lost = delta - 1;
    if (r->nnr > c->max_no_new_or_repeated_data) {
        r->sync = c->sync_counter_init;
        status = KH_P01_SYNC;
    } else if (r->sync > 0) {
        r->sync--;
        status = KH_P01_SYNC;
    } else {
        status = delta == 1 ? KH_P01_OK : KH_P01_OKSOMELOST;
    }
    r->nnr = 0;
    return status;
}

static void add(kh_e2e_rx *r, int32_t ps)
{
    int32_t w = r->cfg.window_size;
    if (r->n == w) {
        uint8_t old = r->window[r->head];
        r->ok -= old == KH_PS_OK;
        r->error -= old == KH_PS_ERROR;
        r->window[r->head] = (uint8_t)ps;
        r->head = (r->head + 1) % w;
    } else {
        r->window[(r->head + r->n) % w] = (uint8_t)ps;
        r->n++;
    }
    r->ok += ps == KH_PS_OK;
    r->error += ps == KH_PS_ERROR;
}

static int32_t sm_check(kh_e2e_rx *r, int32_t ps)
{
    const kh_e2e_cfg *c = &r->cfg;
    int32_t st = r->state;
    if (st == KH_SM_NODATA) {
        if (ps != KH_PS_ERROR && ps != KH_PS_NONEWDATA) {
            r->state = KH_SM_INIT;
        }
        return r->state;
    }
    add(r, ps);
    if (st == KH_SM_INIT) {
        if (r->error <= c->max_error_state_init && r->ok >= c->min_ok_state_init) {
            r->state = KH_SM_VALID;
        } else if (r->error > c->max_error_state_init) {
            r->state = KH_SM_INVALID;
        }
    } else if (st == KH_SM_VALID) {
        if (!(r->error <= c->max_error_state_valid && r->ok >= c->min_ok_state_valid)) {
            r->state = KH_SM_INVALID;
        }
    } else if (st == KH_SM_INVALID) {
        if (r->error <= c->max_error_state_invalid && r->ok >= c->min_ok_state_invalid) {
            r->state = KH_SM_VALID;
        }
    }
    return r->state;
}

static int32_t judge(kh_e2e_rx *r, int32_t status)
{
    int32_t before = r->state, after;
    r->counts[status]++;
    after = sm_check(r, kh_e2e_profile_status(status));
    if (after == KH_SM_INVALID && before != KH_SM_INVALID) {
        r->invalid_episodes++;
    }
    return after;
}

void kh_e2e_rx_crc_error(kh_e2e_rx *r)
{
    widen(r);
    judge(r, KH_P01_WRONGCRC);
}

int32_t kh_e2e_rx_no_new_data(kh_e2e_rx *r)
{
    r->nnr = min14(r->nnr + 1);
    widen(r);
    return judge(r, KH_P01_NONEWDATA);
}

int kh_e2e_rx_check(kh_e2e_rx *r, int32_t counter, double t, int32_t *status, int32_t *lost)
{
    int32_t st = p01_check(r, counter, t);
    int32_t state;
    if (st == KH_P01_EARLY) { /* not the sender's next frame: counted, never judged */
        r->counts[st]++;
        *status = st;
        *lost = 0;
        return 0;
    }
    state = judge(r, st);
    *status = st;
    *lost = (st == KH_P01_OK || st == KH_P01_OKSOMELOST) ? r->lost : 0;
    return kh_e2e_profile_status(st) == KH_PS_OK && state == KH_SM_VALID;
}

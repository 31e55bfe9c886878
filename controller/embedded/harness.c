/*
 * The test harness of the shared library: the law on n states at once, for the
 * equivalence tests (ctypes).  Row i uses designs[design_idx[i]].
 */
#include <stddef.h>
#include <stdint.h>

#include "e2e_sm.h"
#include "law.h"

/* in: n x 6 (x1, x2, r1, r2, r1_dot, r2_dot); out: n kh_out; rc: n results. */
void kh_law_batch(const kh_design *designs, const int32_t *design_idx, const double *in,
                  kh_out *out, int32_t *rc, int64_t n)
{
    int64_t i;
    for (i = 0; i < n; i++) {
        const double *x = in + 6 * i;
        rc[i] = kh_law_step(&designs[design_idx[i]], x[0], x[1], x[2], x[3], x[4], x[5], &out[i]);
    }
}

size_t kh_sizeof_design(void) { return sizeof(kh_design); }
size_t kh_sizeof_out(void) { return sizeof(kh_out); }

/* The E2E receive side for the tests: cfg = (MaxDeltaCounterInit,
 * MaxNoNewOrRepeatedData, SyncCounterInit, WindowSize, then the min OK / max ERROR of
 * INIT, VALID, INVALID). */
void kh_harness_e2e_init(kh_e2e_rx *r, const int32_t cfg[10], double min_gap_s)
{
    kh_e2e_cfg c;
    c.max_delta_counter_init = cfg[0];
    c.max_no_new_or_repeated_data = cfg[1];
    c.sync_counter_init = cfg[2];
    c.window_size = cfg[3];
    c.min_ok_state_init = cfg[4];
    c.max_error_state_init = cfg[5];
    c.min_ok_state_valid = cfg[6];
    c.max_error_state_valid = cfg[7];
    c.min_ok_state_invalid = cfg[8];
    c.max_error_state_invalid = cfg[9];
    c.min_gap_s = min_gap_s;
    kh_e2e_rx_init(r, &c);
}

int32_t kh_harness_e2e_state(const kh_e2e_rx *r) { return r->state; }
size_t kh_sizeof_e2e_rx(void) { return sizeof(kh_e2e_rx); }

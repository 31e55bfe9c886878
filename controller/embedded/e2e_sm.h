/*
 * The E2E receive side of the peer's cyclic frames, as hil/protocol/e2e_sm.py
 * specifies it: the Profile 1 check with SyncCounter and MaxNoNewOrRepeatedData, the
 * arrival-time check (EARLY: counted and dropped, never judged), the status mapping
 * and the E2E state machine (a window of profile statuses; NODATA, INIT, VALID,
 * INVALID).  A frame's data is used only
 * when its status is OK and the state, after it, is VALID.  Fixed size, no heap.
 */
#ifndef KH_E2E_SM_H
#define KH_E2E_SM_H

#include <stdint.h>

#define KH_SM_MAX_WINDOW 64

/* Profile 1 statuses (P01Status), in the Python enum's order. */
enum {
    KH_P01_OK = 0,
    KH_P01_OKSOMELOST,
    KH_P01_NONEWDATA,
    KH_P01_WRONGCRC,
    KH_P01_BADCOUNTER,
    KH_P01_INITIAL,
    KH_P01_REPEATED,
    KH_P01_WRONGSEQUENCE,
    KH_P01_SYNC,
    KH_P01_EARLY,
    KH_P01_NSTATUS
};

/* Profile statuses for the state machine (ProfileStatus). */
enum { KH_PS_OK = 0, KH_PS_REPEATED, KH_PS_WRONGSEQUENCE, KH_PS_NONEWDATA, KH_PS_ERROR };

/* State machine states (SMState). */
enum { KH_SM_DEINIT = 0, KH_SM_NODATA, KH_SM_INIT, KH_SM_VALID, KH_SM_INVALID };

typedef struct {
    int32_t max_delta_counter_init, max_no_new_or_repeated_data, sync_counter_init;
    int32_t window_size;
    int32_t min_ok_state_init, max_error_state_init;
    int32_t min_ok_state_valid, max_error_state_valid;
    int32_t min_ok_state_invalid, max_error_state_invalid;
    double min_gap_s; /* arrival-time check; 0: off */
} kh_e2e_cfg;

typedef struct {
    kh_e2e_cfg cfg;
    /* Profile 1 */
    int32_t last; /* -1: WaitForFirstData */
    int32_t max_delta, nnr, sync, lost, has_t_last;
    double t_last;
    /* the state machine */
    int32_t state, ok, error, n, head, pad;
    uint8_t window[KH_SM_MAX_WINDOW];
    int64_t counts[KH_P01_NSTATUS];
    int64_t invalid_episodes;
} kh_e2e_rx;

void kh_e2e_rx_init(kh_e2e_rx *r, const kh_e2e_cfg *cfg);
void kh_e2e_rx_reset(kh_e2e_rx *r);
int32_t kh_e2e_profile_status(int32_t p01);
/* A frame of this ID failed its CRC. */
void kh_e2e_rx_crc_error(kh_e2e_rx *r);
/* No new frame since the last call. */
int32_t kh_e2e_rx_no_new_data(kh_e2e_rx *r);
/* A frame with a good CRC: its P01 status in *status and whether its data may be used
 * (1), with *lost the frames lost before it; `t` its arrival (<= 0: none). */
int kh_e2e_rx_check(kh_e2e_rx *r, int32_t counter, double t, int32_t *status, int32_t *lost);

#endif

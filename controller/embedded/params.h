/*
 * The parameter file written by `hil embedded params` from the validated scenario
 * and rig configuration: one `key value...` line each, numbers in round-trip
 * precision.  Read once at start-up into fixed-size structures.
 */
#ifndef KH_PARAMS_H
#define KH_PARAMS_H

#include <stdint.h>

#include "e2e_sm.h"
#include "law.h"
#include "modes.h"

#define KH_MAX_POINTS 64

typedef struct {
    char scenario[128];
    kh_design design;
    kh_refs refs;
    kh_modes_cfg modes;
    double rate_hz;
    double status_period_s;
    double phase_margin_s; /* wall s after PlantTemps */
    double envelope[4];    /* dT1 lo, hi, dT2 lo, hi */
    int32_t envelope_points;
    int32_t n_points;
    double points[KH_MAX_POINTS][2]; /* operating points, in the scenario's order */
    int32_t sched_fifo_priority;
    int32_t mlockall;
    int64_t timer_slack_ns;
    /* the E2E receive side of the plant's cyclic frames (rig [e2e]); min_gap_s is
     * min_gap_cycles * the sender's period, in simulated s (divided by the speed-up) */
    kh_e2e_cfg e2e;
    double min_gap_cycles;
    double sender_period_s[4]; /* PlantTemps, PlantStatus, PlantClock, PlantSession */
    int32_t security_mode;     /* SetPoints: 0 off, 1 unauthenticated (a lab bench), 2 SecOC */
    int32_t pad;
    double setpoint_lifetime_s;
} kh_params;

/* 0 on success; otherwise -1 with a message naming the file, line and key in err. */
int kh_params_load(const char *path, kh_params *p, char *err, int errlen);

/* The first failing condition of eq. 25 over the operating points, then over the
 * envelope grid (worst lambda_max), as `hil analyze` finds it; 0 when feasible. */
int32_t kh_params_check(const kh_params *p, double *value, double state[2]);

#endif

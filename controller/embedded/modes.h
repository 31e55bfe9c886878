/*
 * The controller's decisions, as controller/modes.py takes them: WAITING until the
 * first valid temperatures and the plant's clock and session; RUNNING with the law's
 * command; SAFE on stale or invalid temperatures (zero heat, back to RUNNING on fresh
 * valid data); FAULT when the law fails or gives a non-finite command.  The bumpless
 * takeover starts from the delivered heat and slews to the law's command.  Pure.
 */
#ifndef KH_MODES_H
#define KH_MODES_H

#include <stdint.h>

#include "law.h"

/* CtrlState and FaultCode: the DBC's value tables (the generated header's choices). */
enum { KH_WAITING = 0, KH_RUNNING = 1, KH_SAFE = 2, KH_FAULT = 3 };
enum {
    KH_FC_NONE = 0,
    KH_FC_SENSOR_STALE = 1,
    KH_FC_SENSOR_INVALID = 2,
    KH_FC_INFEASIBLE_STATE = 3,
    KH_FC_OVERRUN = 4,
    KH_FC_INTERNAL_ERROR = 5,
    KH_FC_NONFINITE_OUTPUT = 6,
    KH_FC_COMMAND_SATURATED = 7
};

#define KH_MAX_SEGMENTS 64

/* Piecewise-linear references (hil.analysis.build.References). */
typedef struct {
    double initial[2];
    int32_t n[2];
    double seg[2][KH_MAX_SEGMENTS][4]; /* (t_start, t_end, v_from, v_to), sorted */
} kh_refs;

typedef struct {
    double period_s, stale_s, command_limit_W, slew_W_per_s, plant_watchdog_s;
} kh_modes_cfg;

/* What the controller knows at one cycle (controller.modes.Inputs). */
typedef struct {
    double now, t_plant;
    int32_t has_temps, has_plant, has_session, clock_known, has_sp;
    int32_t temps_status;
    double dT1, dT2, age_s;
    int32_t plant_mode, under_control, sp_override, pad;
    double Tf1_act, Tf2_act, control_start, dT1_ref, dT2_ref;
} kh_inputs;

/* Changes worth telling, as bits of kh_decision.changes. */
enum {
    KH_CH_STATE = 1,
    KH_CH_ORIGIN = 2,
    KH_CH_OVERRIDE = 4,
    KH_CH_TAKEOVER_START = 8,
    KH_CH_TAKEOVER_DONE = 16,
    KH_CH_LAW_ERROR = 32
};

typedef struct {
    int32_t state, fault;
    double u[2];
    int32_t has_out, controlled, override, changes;
    double refs[2];
    int32_t old_state, old_fault;
    int32_t origin_resumed, law_error;
    kh_out out;
} kh_decision;

typedef struct {
    kh_modes_cfg cfg;
    const kh_design *design;
    const kh_refs *refs;
    int32_t state, fault;
    int32_t has_t0, override;
    double t0;
    double refs_now[2];
    int64_t infeasible_cycles, saturated_cycles, takeovers;
    int32_t has_takeover, takeover_active;
    double takeover[2];
    int32_t has_left_running, pad;
    double left_running;
} kh_modes;

void kh_refs_at(const kh_refs *r, int ch, double t, double *v, double *rate);
void kh_modes_init(kh_modes *m, const kh_modes_cfg *cfg, const kh_design *d, const kh_refs *r);
void kh_modes_decide(kh_modes *m, const kh_inputs *in, kh_decision *dec);
void kh_modes_stop(kh_modes *m);

#endif

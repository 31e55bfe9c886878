/* The controller's state machine (controller/modes.py, ControllerModes.decide). */
#include "modes.h"

#include <math.h>
#include <string.h>

void kh_refs_at(const kh_refs *r, int ch, double t, double *v, double *rate)
{
    int32_t i;
    *v = r->initial[ch];
    *rate = 0.0;
    for (i = 0; i < r->n[ch]; i++) {
        const double *s = r->seg[ch][i];
        if (t < s[0]) {
            break;
        }
        if (t >= s[1]) {
            *v = s[3];
            *rate = 0.0;
        } else {
            *v = s[2] + (s[3] - s[2]) * (t - s[0]) / (s[1] - s[0]);
            *rate = (s[3] - s[2]) / (s[1] - s[0]);
        }
    }
}

void kh_modes_init(kh_modes *m, const kh_modes_cfg *cfg, const kh_design *d, const kh_refs *r)
{
    memset(m, 0, sizeof *m);
    m->cfg = *cfg;
    m->design = d;
    m->refs = r;
    m->state = KH_WAITING;
    m->fault = KH_FC_NONE;
    m->refs_now[0] = NAN;
    m->refs_now[1] = NAN;
}

static void set_state(kh_modes *m, kh_decision *dec, int32_t state, int32_t fault)
{
    if (state != m->state || fault != m->fault) {
        if (!(dec->changes & KH_CH_STATE)) {
            dec->old_state = m->state;
            dec->old_fault = m->fault;
        }
        dec->changes |= KH_CH_STATE;
    }
    m->state = state;
    m->fault = fault;
}

/* The operator's set-points while SetPoints says override, the scenario's otherwise. */
static void references(kh_modes *m, const kh_inputs *in, double sc[4], kh_decision *dec)
{
    if (in->has_sp && in->sp_override) {
        if (!m->override) {
            dec->changes |= KH_CH_OVERRIDE;
        }
        m->override = 1;
        sc[0] = in->dT1_ref;
        sc[1] = in->dT2_ref;
        sc[2] = 0.0;
        sc[3] = 0.0;
        return;
    }
    if (m->override) {
        dec->changes |= KH_CH_OVERRIDE;
    }
    m->override = 0;
}

static void control(kh_modes *m, const kh_inputs *in, kh_decision *dec, double u[2])
{
    double r[4], tau;
    int rc, flag;
    if (!m->has_t0) {
        m->has_t0 = 1;
        if (in->has_session && in->under_control) {
            m->t0 = in->control_start;
            dec->origin_resumed = 1;
        } else {
            m->t0 = in->t_plant;
        }
        dec->changes |= KH_CH_ORIGIN;
    }
    tau = in->t_plant - m->t0;
    kh_refs_at(m->refs, 0, tau, &r[0], &r[2]);
    kh_refs_at(m->refs, 1, tau, &r[1], &r[3]);
    references(m, in, r, dec);
    m->refs_now[0] = r[0];
    m->refs_now[1] = r[1];
    rc = kh_law_step(m->design, in->dT1, in->dT2, r[0], r[1], r[2], r[3], &dec->out);
    if (rc != KH_LAW_OK) {
        dec->law_error = rc;
        dec->changes |= KH_CH_LAW_ERROR;
        set_state(m, dec, KH_FAULT, KH_FC_INTERNAL_ERROR);
        u[0] = 0.0;
        u[1] = 0.0;
        return;
    }
    dec->has_out = 1;
    flag = kh_safe_command(dec->out.u1, dec->out.u2, m->cfg.command_limit_W, &u[0], &u[1]);
    if (flag == KH_SAT_NONFINITE) {
        set_state(m, dec, KH_FAULT, KH_FC_NONFINITE_OUTPUT);
    } else if (dec->out.failing != KH_FEAS_OK) {
        m->infeasible_cycles++;
        set_state(m, dec, KH_RUNNING, KH_FC_INFEASIBLE_STATE);
    } else if (flag == KH_SAT_CLAMPED) {
        m->saturated_cycles++;
        set_state(m, dec, KH_RUNNING, KH_FC_COMMAND_SATURATED);
    } else {
        set_state(m, dec, KH_RUNNING, KH_FC_NONE);
    }
}

static double clampd(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* Bounds the command jump of a (re)started controller to slew x T per cycle. */
static void bumpless(kh_modes *m, const kh_inputs *in, double u[2], kh_decision *dec)
{
    double step, n1, n2;
    if (m->cfg.slew_W_per_s <= 0) {
        return;
    }
    if (!m->has_takeover) {
        m->has_takeover = 1;
        if (in->has_plant) {
            m->takeover[0] = in->Tf1_act;
            m->takeover[1] = in->Tf2_act;
        } else {
            m->takeover[0] = u[0];
            m->takeover[1] = u[1];
        }
        m->takeover_active = 1;
        m->takeovers++;
        dec->changes |= KH_CH_TAKEOVER_START;
    }
    if (!m->takeover_active) {
        return;
    }
    step = m->cfg.slew_W_per_s * m->cfg.period_s;
    n1 = m->takeover[0] + clampd(u[0] - m->takeover[0], -step, step);
    n2 = m->takeover[1] + clampd(u[1] - m->takeover[1], -step, step);
    m->takeover[0] = n1;
    m->takeover[1] = n2;
    if (n1 == u[0] && n2 == u[1]) {
        m->takeover_active = 0;
        dec->changes |= KH_CH_TAKEOVER_DONE;
    }
    u[0] = n1;
    u[1] = n2;
}

static void command(kh_modes *m, const kh_inputs *in, double u[2], kh_decision *dec)
{
    if (m->state != KH_RUNNING) {
        int dropped;
        if (!m->has_left_running) {
            m->has_left_running = 1;
            m->left_running = in->now;
        }
        dropped = !in->has_plant || in->plant_mode != 1;
        if (dropped || in->now - m->left_running > m->cfg.plant_watchdog_s) {
            m->has_takeover = 0;
        }
        u[0] = 0.0;
        u[1] = 0.0;
        return;
    }
    m->has_left_running = 0;
    bumpless(m, in, u, dec);
}

void kh_modes_decide(kh_modes *m, const kh_inputs *in, kh_decision *dec)
{
    double u[2] = {0.0, 0.0};
    memset(dec, 0, sizeof *dec);
    dec->old_state = m->state;
    dec->old_fault = m->fault;
    if (!in->has_temps) {
        set_state(m, dec, KH_WAITING, KH_FC_NONE);
    } else if (in->age_s > m->cfg.stale_s) {
        set_state(m, dec, KH_SAFE, KH_FC_SENSOR_STALE);
    } else if (in->temps_status != 0) {
        set_state(m, dec, KH_SAFE, KH_FC_SENSOR_INVALID);
    } else if (!m->has_t0 && !(in->clock_known && in->has_session)) {
        set_state(m, dec, KH_WAITING, KH_FC_NONE);
    } else {
        dec->controlled = 1;
        control(m, in, dec, u);
    }
    command(m, in, u, dec);
    dec->state = m->state;
    dec->fault = m->fault;
    dec->u[0] = u[0];
    dec->u[1] = u[1];
    dec->refs[0] = m->refs_now[0];
    dec->refs[1] = m->refs_now[1];
    dec->override = m->override;
}

void kh_modes_stop(kh_modes *m) { m->state = KH_SAFE; }

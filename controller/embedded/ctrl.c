/* The control cycle (see ctrl.h). */
#include "ctrl.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const char *STATE_NAME[] = {"WAITING", "RUNNING", "SAFE", "FAULT"};
static const char *FAULT_NAME[] = {"NONE", "SENSOR_STALE", "SENSOR_INVALID",
                                   "INFEASIBLE_STATE", "OVERRUN", "INTERNAL_ERROR",
                                   "NONFINITE_OUTPUT", "COMMAND_SATURATED"};

void kh_stats_add(kh_stats *s, double v)
{
    s->v[s->n % KH_STATS] = v;
    s->n++;
    if (s->n == 1 || v > s->max) {
        s->max = v;
    }
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

void kh_stats_summary(const kh_stats *s, double out[3])
{
    static double tmp[KH_STATS];
    int64_t n = s->n < KH_STATS ? s->n : KH_STATS;
    if (n == 0) {
        out[0] = out[1] = out[2] = 0.0;
        return;
    }
    memcpy(tmp, s->v, (size_t)n * sizeof(double));
    qsort(tmp, (size_t)n, sizeof(double), cmp);
    out[0] = tmp[(n - 1) / 2];
    out[1] = tmp[(int64_t)floor(0.99 * (double)(n - 1))];
    out[2] = s->max;
}

void kh_ctrl_init(kh_ctrl *c, const kh_params *p, double speed, double duration_s, double mono0)
{
    double T = 1.0 / p->rate_hz;
    memset(c, 0, sizeof *c);
    c->p = p;
    c->speed = speed;
    c->mono0 = mono0;
    c->duration_s = duration_s;
    {
        kh_e2e_cfg sm[KH_NCHECKED];
        int k;
        for (k = 0; k < KH_NCHECKED; k++) {
            sm[k] = p->e2e;
            sm[k].max_delta_counter_init = kh_rx_max_delta(k);
            sm[k].min_gap_s = p->min_gap_cycles * p->sender_period_s[k] / speed;
        }
        kh_rx_init(&c->rx, sm);
    }
    kh_tx_init(&c->tx);
    kh_modes_init(&c->modes, &p->modes, &p->design, &p->refs);
    c->status_every = (int64_t)nearbyint(p->status_period_s / T);
    if (c->status_every < 1) {
        c->status_every = 1;
    }
}

static void tx_failed(kh_ctrl *c, uint32_t id)
{
    c->tx_errors++;
    if (c->tx_errors == 1 || c->tx_errors == 10 || c->tx_errors == 100 ||
        c->tx_errors % 10000 == 0) {
        fprintf(stderr, "embedded controller: send of 0x%03X failed (%lld so far)\n",
                (unsigned)id, (long long)c->tx_errors);
    }
}

/* Sends the queued frames; each one that did not go is counted as a send error. */
static void tx_flush(kh_ctrl *c, const kh_io *io)
{
    int32_t i, went;
    if (io->flush == NULL || c->n_queued == 0) {
        c->n_queued = 0;
        return;
    }
    went = io->flush(io->ctx);
    for (i = 0; i < c->n_queued; i++) {
        if (i < went) {
            c->tx_frames++;
        } else {
            tx_failed(c, c->tx_queued[i]);
        }
    }
    c->n_queued = 0;
}

static void send(kh_ctrl *c, const kh_io *io, uint32_t id, const uint8_t data[8])
{
    if (io->flush != NULL && c->n_queued == KH_TX_BATCH) {
        tx_flush(c, io);
    }
    if (io->send(io->ctx, id, data) != 0) {
        tx_failed(c, id);
    } else if (io->flush != NULL) {
        c->tx_queued[c->n_queued++] = id;
    } else {
        c->tx_frames++;
    }
}

/* Simulated time on the plant's clock, extrapolated from its last PlantClock frame. */
static double plant_time(const kh_ctrl *c, double now)
{
    if (!c->rx.have[KH_PLANT_CLOCK]) {
        return (now - c->mono0) * c->speed;
    }
    return c->rx.sim_time + (now - c->rx.arrived[KH_PLANT_CLOCK]) * c->speed;
}

static void report(const kh_ctrl *c, const kh_decision *d, double t)
{
    if (d->changes & KH_CH_LAW_ERROR) {
        fprintf(stderr, "embedded controller: t=%.3f s: control law failed: %s\n", t,
                d->law_error == KH_LAW_BELOW_ZERO ? "state at or below absolute zero"
                                                  : "division by zero");
    }
    if (d->changes & KH_CH_STATE) {
        fprintf(stderr, "embedded controller: t=%.3f s: state %s -> %s (fault %s)\n", t,
                STATE_NAME[d->old_state & 3], STATE_NAME[d->state & 3],
                FAULT_NAME[d->fault & 7]);
    }
    if ((d->changes & KH_CH_ORIGIN) && d->origin_resumed) {
        fprintf(stderr,
                "embedded controller: plant under control since t=%.3f s: resuming the "
                "scenario at %.3f s\n",
                c->modes.t0, t - c->modes.t0);
    }
    if (d->changes & KH_CH_TAKEOVER_DONE) {
        fprintf(stderr, "embedded controller: takeover complete: the law is in charge\n");
    }
}

static int32_t status_flags(const kh_decision *d, int32_t override, int32_t fault)
{
    int32_t flags = 0;
    if (d->has_out && d->out.failing == KH_FEAS_OK) {
        flags |= 1;
    }
    if (override) {
        flags |= 2;
    }
    if (fault == KH_FC_COMMAND_SATURATED) {
        flags |= 4;
    }
    return flags;
}

static void send_status(kh_ctrl *c, const kh_io *io, const kh_decision *d)
{
    uint8_t data[8];
    uint32_t id;
    const kh_out *o = d->has_out ? &d->out : NULL;
    int32_t flags = status_flags(d, c->modes.override, c->modes.fault);
    id = kh_pack_ctrl_status(&c->tx, c->modes.state, c->modes.fault,
                             o ? 1.0 - o->lambda_max : 0.0, o ? o->sigma : 0.0,
                             o ? o->eps : 0.0, flags, data);
    send(c, io, id, data);
    id = kh_pack_ctrl_gains(&c->tx, o ? o->k1 : 0.0, o ? o->k2 : 0.0, data);
    send(c, io, id, data);
    id = kh_pack_ctrl_sliding(&c->tx, o ? o->s1 : 0.0, o ? o->s2 : 0.0, data);
    send(c, io, id, data);
}

void kh_ctrl_step(kh_ctrl *c, const kh_io *io, int64_t index, double now, double *rx_temps)
{
    kh_frame f;
    kh_inputs in;
    kh_rx *rx = &c->rx;
    kh_decision *d = &c->last;
    uint8_t data[8];
    uint32_t id;
    int fresh = 0;
    double t;

    /* read */
    while (io->recv(io->ctx, &f) == 1) {
        double arrived = (f.ts >= 0.0 && f.ts <= now + 1e-4) ? f.ts : now;
        kh_rx_frame(rx, f.id, f.data, f.len, f.ts, arrived);
    }
    memset(&in, 0, sizeof in);
    in.now = now * c->speed;
    in.t_plant = t = plant_time(c, now);
    if (rx->have[KH_PLANT_TEMPS]) {
        fresh = rx->fresh[KH_PLANT_TEMPS];
        rx->fresh[KH_PLANT_TEMPS] = 0;
        in.has_temps = 1;
        in.dT1 = rx->dT1;
        in.dT2 = rx->dT2;
        in.temps_status = rx->sensor_status;
        in.age_s = (now - rx->arrived[KH_PLANT_TEMPS]) * c->speed;
    }
    if (rx->have[KH_PLANT_STATUS]) {
        in.has_plant = 1;
        in.plant_mode = rx->plant_mode;
        in.Tf1_act = rx->Tf1_act;
        in.Tf2_act = rx->Tf2_act;
    }
    if (rx->have[KH_PLANT_SESSION]) {
        in.has_session = 1;
        in.under_control = (rx->session_flags & 1) != 0;
        in.control_start = rx->control_start;
    }
    /* SetPoints only on a lab bench (no SecOC here); an override lapses
     * setpoint_lifetime_s after its last accepted frame */
    if (rx->have[KH_SET_POINTS] && c->p->security_mode == 1 &&
        (now - rx->arrived[KH_SET_POINTS]) * c->speed <= c->p->setpoint_lifetime_s) {
        in.has_sp = 1;
        in.sp_override = rx->override == 1;
        in.dT1_ref = rx->dT1_ref;
        in.dT2_ref = rx->dT2_ref;
    }
    in.clock_known = rx->have[KH_PLANT_CLOCK];

    /* decide */
    kh_modes_decide(&c->modes, &in, d);
    report(c, d, t);
    *rx_temps = (d->controlled && in.has_temps && fresh) ? rx->arrived[KH_PLANT_TEMPS] : -1.0;

    /* write: HeatCmd first, then the status frames, in one flush; the clock read after
     * it is both the command's latency and the cycle's end (main.c) */
    id = kh_pack_heat_cmd(&c->tx, d->state, d->u[0], d->u[1], data);
    send(c, io, id, data);
    if (index % c->status_every == 0) {
        send_status(c, io, d);
    }
    tx_flush(c, io);
    c->sent_at = io->clock ? io->clock(io->ctx) : now;
    if (in.has_temps && fresh && d->state == KH_RUNNING) {
        kh_stats_add(&c->latency, c->sent_at - rx->arrived[KH_PLANT_TEMPS]);
    }
    if (c->duration_s >= 0.0 && c->modes.has_t0 && t - c->modes.t0 >= c->duration_s) {
        c->stop = 1;
    }
}

void kh_ctrl_final_safe(kh_ctrl *c, const kh_io *io)
{
    uint8_t data[8];
    uint32_t id;
    kh_decision none;
    kh_modes_stop(&c->modes);
    id = kh_pack_heat_cmd(&c->tx, KH_SAFE, 0.0, 0.0, data);
    send(c, io, id, data);
    memset(&none, 0, sizeof none);
    send_status(c, io, &none);
    tx_flush(c, io);
}

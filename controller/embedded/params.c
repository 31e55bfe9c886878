/* Reading the parameter file and checking the design's feasibility over its envelope. */
#include "params.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define NKEYS 32

static int nums(char *s, double *v, int max)
{
    int n = 0;
    char *end;
    while (n < max) {
        while (*s == ' ' || *s == '\t') {
            s++;
        }
        if (*s == '\0' || *s == '\n' || *s == '#') {
            break;
        }
        errno = 0;
        v[n] = strtod(s, &end);
        if (end == s || errno == ERANGE) {
            return -1;
        }
        s = end;
        n++;
    }
    while (*s == ' ' || *s == '\t') {
        s++;
    }
    return (*s == '\0' || *s == '\n' || *s == '#') ? n : -1;
}

static void ramp_of(kh_ramp *r, const double *v)
{
    r->lo = v[0];
    r->hi = v[1];
    r->e_lo = v[2];
    r->e_hi = v[3];
    r->on = (int32_t)v[4];
    r->pad = 0;
}

/* key, number of values */
static const struct {
    const char *key;
    int n;
} KEYS[] = {
    {"coeffs", 6},         {"c_range", 2},          {"eta", 2},
    {"phi", 2},            {"sigma", 5},            {"eps", 5},
    {"bound", 1},          {"command_limit_W", 1},  {"rate_hz", 1},
    {"initial", 2},        {"segment", 5},          {"envelope", 5},
    {"point", 2},          {"stale_timeout_s", 1},  {"status_period_s", 1},
    {"phase_margin_s", 1}, {"takeover_slew_W_per_s", 1},
    {"watchdog_timeout_s", 1}, {"sched_fifo_priority", 1}, {"mlockall", 1},
    {"timer_slack_ns", 1}, {"e2e", 9}, {"min_gap_cycles", 1}, {"sender_period_s", 4},
    {"security_mode", 1}, {"setpoint_lifetime_s", 1},
};

int kh_params_load(const char *path, kh_params *p, char *err, int errlen)
{
    FILE *f = fopen(path, "r");
    char line[512];
    int lineno = 0, i;
    int64_t seen = 0;
    size_t nk = sizeof KEYS / sizeof KEYS[0];
    if (f == NULL) {
        snprintf(err, (size_t)errlen, "%s: cannot open parameter file: %s", path, strerror(errno));
        return -1;
    }
    memset(p, 0, sizeof *p);
    p->design.sigma_override = NAN;
    p->timer_slack_ns = -1;
    while (fgets(line, sizeof line, f) != NULL) {
        char key[64];
        double v[16];
        int off = 0, n;
        size_t k;
        lineno++;
        if (line[0] == '#' || line[0] == '\n' || line[0] == '\0') {
            continue;
        }
        if (sscanf(line, "%63s%n", key, &off) != 1) {
            continue;
        }
        if (strcmp(key, "scenario") == 0) {
            if (sscanf(line + off, "%127s", p->scenario) != 1) {
                goto bad;
            }
            continue;
        }
        for (k = 0; k < nk; k++) {
            if (strcmp(key, KEYS[k].key) == 0) {
                break;
            }
        }
        if (k == nk) {
            snprintf(err, (size_t)errlen, "%s:%d: unknown key '%s'", path, lineno, key);
            fclose(f);
            return -1;
        }
        n = nums(line + off, v, 16);
        if (n != KEYS[k].n) {
            goto bad;
        }
        seen |= (int64_t)1 << k;
        if (strcmp(key, "coeffs") == 0) {
            p->design.Tamb = v[0];
            p->design.a1 = v[1];
            p->design.a2 = v[2];
            p->design.A = v[3];
            p->design.B = v[4];
            p->design.C = v[5];
        } else if (strcmp(key, "c_range") == 0) {
            p->design.cmin = v[0];
            p->design.cmax = v[1];
        } else if (strcmp(key, "eta") == 0) {
            p->design.eta[0] = v[0];
            p->design.eta[1] = v[1];
        } else if (strcmp(key, "phi") == 0) {
            p->design.phi[0] = v[0];
            p->design.phi[1] = v[1];
        } else if (strcmp(key, "sigma") == 0) {
            ramp_of(&p->design.sigma, v);
        } else if (strcmp(key, "eps") == 0) {
            ramp_of(&p->design.eps, v);
        } else if (strcmp(key, "bound") == 0) {
            p->design.bound = (int32_t)v[0];
        } else if (strcmp(key, "command_limit_W") == 0) {
            p->design.command_limit_W = v[0];
            p->modes.command_limit_W = v[0];
        } else if (strcmp(key, "rate_hz") == 0) {
            p->rate_hz = v[0];
        } else if (strcmp(key, "initial") == 0) {
            p->refs.initial[0] = v[0];
            p->refs.initial[1] = v[1];
        } else if (strcmp(key, "segment") == 0) {
            int ch = (int)v[0] - 1;
            if (ch < 0 || ch > 1 || p->refs.n[ch] >= KH_MAX_SEGMENTS) {
                goto bad;
            }
            memcpy(p->refs.seg[ch][p->refs.n[ch]++], &v[1], 4 * sizeof(double));
        } else if (strcmp(key, "envelope") == 0) {
            memcpy(p->envelope, v, 4 * sizeof(double));
            p->envelope_points = (int32_t)v[4];
        } else if (strcmp(key, "point") == 0) {
            if (p->n_points >= KH_MAX_POINTS) {
                goto bad;
            }
            p->points[p->n_points][0] = v[0];
            p->points[p->n_points][1] = v[1];
            p->n_points++;
        } else if (strcmp(key, "stale_timeout_s") == 0) {
            p->modes.stale_s = v[0];
        } else if (strcmp(key, "status_period_s") == 0) {
            p->status_period_s = v[0];
        } else if (strcmp(key, "phase_margin_s") == 0) {
            p->phase_margin_s = v[0];
        } else if (strcmp(key, "takeover_slew_W_per_s") == 0) {
            p->modes.slew_W_per_s = v[0];
        } else if (strcmp(key, "watchdog_timeout_s") == 0) {
            p->modes.plant_watchdog_s = v[0];
        } else if (strcmp(key, "sched_fifo_priority") == 0) {
            p->sched_fifo_priority = (int32_t)v[0];
        } else if (strcmp(key, "mlockall") == 0) {
            p->mlockall = (int32_t)v[0];
        } else if (strcmp(key, "timer_slack_ns") == 0) {
            p->timer_slack_ns = (int64_t)v[0];
        } else if (strcmp(key, "e2e") == 0) {
            kh_e2e_cfg *e = &p->e2e;
            e->max_no_new_or_repeated_data = (int32_t)v[0];
            e->sync_counter_init = (int32_t)v[1];
            e->window_size = (int32_t)v[2];
            e->min_ok_state_init = (int32_t)v[3];
            e->max_error_state_init = (int32_t)v[4];
            e->min_ok_state_valid = (int32_t)v[5];
            e->max_error_state_valid = (int32_t)v[6];
            e->min_ok_state_invalid = (int32_t)v[7];
            e->max_error_state_invalid = (int32_t)v[8];
        } else if (strcmp(key, "min_gap_cycles") == 0) {
            p->min_gap_cycles = v[0];
        } else if (strcmp(key, "sender_period_s") == 0) {
            memcpy(p->sender_period_s, v, 4 * sizeof(double));
        } else if (strcmp(key, "security_mode") == 0) {
            p->security_mode = (int32_t)v[0];
        } else if (strcmp(key, "setpoint_lifetime_s") == 0) {
            p->setpoint_lifetime_s = v[0];
        }
    }
    fclose(f);
    for (i = 0; i < (int)nk; i++) { /* every key is required */
        if (strcmp(KEYS[i].key, "segment") != 0 && strcmp(KEYS[i].key, "point") != 0 &&
            !(seen & ((int64_t)1 << i))) {
            snprintf(err, (size_t)errlen, "%s: required key '%s' missing", path, KEYS[i].key);
            return -1;
        }
    }
    if (!(p->rate_hz > 0.0) || !(p->design.cmin > 0.0 && p->design.cmin < p->design.cmax) ||
        !(p->design.phi[0] > 0.0 && p->design.phi[1] > 0.0) ||
        !(p->design.eta[0] > 0.0 && p->design.eta[1] > 0.0) ||
        !(p->status_period_s > 0.0) || !(p->modes.stale_s > 0.0) || p->n_points < 1 ||
        p->envelope_points < 2 || p->e2e.window_size < 1 ||
        p->e2e.window_size > KH_SM_MAX_WINDOW || p->e2e.sync_counter_init < 1 ||
        !(p->setpoint_lifetime_s > 0.0)) {
        snprintf(err, (size_t)errlen,
                 "%s: parameters out of range (rate_hz, c_range, eta, phi, timing, points, e2e): "
                 "write it with `hil embedded params`",
                 path);
        return -1;
    }
    p->modes.period_s = 1.0 / p->rate_hz;
    return 0;
bad:
    snprintf(err, (size_t)errlen, "%s:%d: bad value(s) for '%s'", path, lineno, line);
    fclose(f);
    return -1;
}

static int32_t check_at(const kh_params *p, double x1, double x2, double *value, double *lam)
{
    double D[4];
    if (kh_majorant_at(&p->design, x1, x2, D) != KH_LAW_OK) {
        *value = NAN;
        *lam = NAN;
        return KH_FEAS_LAMBDA;
    }
    *lam = kh_lambda_max(D[0], D[1], D[2], D[3]);
    return kh_feasible(D[0], D[1], D[2], D[3], value);
}

int32_t kh_params_check(const kh_params *p, double *value, double state[2])
{
    int32_t i, j, f, worst_f = KH_FEAS_OK;
    double lam, worst = -INFINITY, wv = 0.0, wx[2] = {0.0, 0.0};
    int n = p->envelope_points;
    for (i = 0; i < p->n_points; i++) {
        f = check_at(p, p->points[i][0], p->points[i][1], value, &lam);
        if (f != KH_FEAS_OK) {
            state[0] = p->points[i][0];
            state[1] = p->points[i][1];
            return f;
        }
    }
    for (i = 0; i < n; i++) {
        double x1 = p->envelope[0] + (p->envelope[1] - p->envelope[0]) * i / (n - 1);
        for (j = 0; j < n; j++) {
            double x2 = p->envelope[2] + (p->envelope[3] - p->envelope[2]) * j / (n - 1);
            double v;
            f = check_at(p, x1, x2, &v, &lam);
            if (lam > worst) {
                worst = lam;
                worst_f = f;
                wv = v;
                wx[0] = x1;
                wx[1] = x2;
            }
        }
    }
    *value = wv;
    state[0] = wx[0];
    state[1] = wx[1];
    return worst_f;
}

/*
 * The kiln SMC law: bounds, D (eq. 29 or structured), h (eq. 22), k0, the cone
 * (eqs. 36-38) and the boundary-layer law (eqs. 14-17), and the output stage.
 * Each expression is written in the Python core's order of operations
 * (controller/law/kiln.py: bounds, majorant_2x2, KilnSMC.step; cone.py; output.py).
 */
#include "law.h"

#include <math.h>

const char *kh_feas_name(int32_t failing)
{
    switch (failing) {
    case KH_FEAS_D11: return "D11 < 1 (eq. 25)";
    case KH_FEAS_D22: return "D22 < 1 (eq. 25)";
    case KH_FEAS_LAMBDA: return "lambda_max(D) < 1 (eq. 25)";
    case KH_FEAS_INVPOS: return "(I - D)^-1 >= 0 (Appendix A)";
    default: return "feasible";
    }
}

double kh_ramp_eval(const kh_ramp *r, double e)
{
    double z = fabs(e);
    if (z <= r->e_lo) {
        return r->lo;
    }
    if (z >= r->e_hi) {
        return r->hi;
    }
    return r->lo + (r->hi - r->lo) * (z - r->e_lo) / (r->e_hi - r->e_lo);
}

double kh_c_hat(const kh_design *d) { return 0.5 * (d->cmin + d->cmax); }

double kh_rel(const kh_design *d) { return (d->cmax - d->cmin) / (2.0 * d->cmin); }

double kh_lambda_max(double d11, double d12, double d21, double d22)
{
    return 0.5 * (d11 + d22 + sqrt(pow(d11 - d22, 2.0) + 4.0 * d12 * d21));
}

int32_t kh_feasible(double d11, double d12, double d21, double d22, double *value)
{
    double lam, det;
    if (!(d11 < 1.0)) {
        *value = d11;
        return KH_FEAS_D11;
    }
    if (!(d22 < 1.0)) {
        *value = d22;
        return KH_FEAS_D22;
    }
    lam = kh_lambda_max(d11, d12, d21, d22);
    if (!(lam < 1.0)) {
        *value = lam;
        return KH_FEAS_LAMBDA;
    }
    det = (1.0 - d11) * (1.0 - d22) - d12 * d21;
    if (!(det > 0.0)) {
        *value = det;
        return KH_FEAS_INVPOS;
    }
    *value = 0.0;
    return KH_FEAS_OK;
}

/* bounds(): f, B at c_hat and the section-3 bounds (F, E = rel * B). */
typedef struct {
    double f1, f2, b11, b21, b22, F1, F2, e11, e21, e22, rel;
} bounds_t;

static int bounds(const kh_design *d, double x1, double x2, bounds_t *bd)
{
    double c = kh_c_hat(d);
    double r = kh_rel(d);
    if (!(d->Tamb + x1 > 0.0 && d->Tamb + x2 > 0.0)) {
        return KH_LAW_BELOW_ZERO;
    }
    bd->f1 = (d->Tamb + x1) / (d->a1 * c) * (-d->A * x1 + d->C * x2);
    bd->f2 = (d->Tamb + x2) / (d->a2 * c) * (d->C * x1 - d->B * x2);
    bd->b11 = (d->Tamb + x1) / (2.0 * d->a1 * c);
    bd->b21 = (d->Tamb + x2) / (2.0 * d->a2 * c);
    bd->b22 = 2.0 * bd->b21;
    bd->F1 = r * fabs(bd->f1);
    bd->F2 = r * fabs(bd->f2);
    bd->e11 = r * bd->b11;
    bd->e21 = r * bd->b21;
    bd->e22 = r * bd->b22;
    bd->rel = r;
    return KH_LAW_OK;
}

static void majorant(const kh_design *d, const bounds_t *bd, double D[4])
{
    D[0] = bd->rel;
    D[1] = 0.0;
    D[3] = bd->rel;
    if (d->bound == KH_BOUND_STRUCTURED) {
        D[2] = 0.0;
    } else {
        D[2] = bd->e21 / bd->b11 + bd->e22 * bd->b21 / (bd->b11 * bd->b22);
    }
}

int kh_majorant_at(const kh_design *d, double x1, double x2, double D[4])
{
    bounds_t bd;
    int rc = bounds(d, x1, x2, &bd);
    if (rc != KH_LAW_OK) {
        return rc;
    }
    majorant(d, &bd, D);
    return KH_LAW_OK;
}

static double sat(double z) { return z < -1.0 ? -1.0 : (z > 1.0 ? 1.0 : z); }

int kh_law_step(const kh_design *d, double x1, double x2, double r1, double r2,
                double r1_dot, double r2_dot, kh_out *o)
{
    bounds_t bd;
    double D[4], g1, g2, h1, h2, det, k10, k20, s1, s2, sigma, eps;
    double a, b, A = INFINITY, Bc = -INFINITY, k1, k2, k1_min, k1_max, v1, v2, u1, u2;
    int inf_a = 1;
    int rc = bounds(d, x1, x2, &bd);
    if (rc != KH_LAW_OK) {
        return rc;
    }
    majorant(d, &bd, D);
    g1 = fabs(r1_dot - bd.f1);
    g2 = fabs(r2_dot - bd.f2);
    h1 = d->eta[0] + bd.F1 + D[0] * g1 + D[1] * g2;
    h2 = d->eta[1] + bd.F2 + D[2] * g1 + D[3] * g2;
    det = (1.0 - D[0]) * (1.0 - D[3]) - D[1] * D[2];
    if (det == 0.0 || 1.0 - D[0] == 0.0) {
        return KH_LAW_DIV_ZERO; /* ZeroDivisionError in the Python core */
    }
    k10 = ((1.0 - D[3]) * h1 + D[1] * h2) / det;
    k20 = (D[2] * h1 + (1.0 - D[0]) * h2) / det;
    s1 = x1 - r1;
    s2 = x2 - r2;
    sigma = kh_ramp_eval(&d->sigma, d->sigma.on == 1 ? s1 : s2);
    eps = kh_ramp_eval(&d->eps, d->eps.on == 1 ? s1 : s2);
    if (!isnan(d->sigma_override)) {
        sigma = d->sigma_override;
    }
    /* cone_lines, cone_gains */
    a = D[1] / (1.0 - D[0]);
    b = h1 / (1.0 - D[0]);
    if (D[2] > 0.0) {
        A = (1.0 - D[3]) / D[2];
        Bc = -h2 / D[2];
        inf_a = isinf(A);
    }
    k2 = sigma * k20;
    k1_min = a * k2 + b;
    k1_max = inf_a ? INFINITY : A * k2 + Bc;
    k1 = isinf(k1_max) ? k1_min : (1.0 - eps) * k1_min + eps * k1_max;
    v1 = r1_dot - bd.f1 - sat(s1 / d->phi[0]) * k1;
    v2 = r2_dot - bd.f2 - sat(s2 / d->phi[1]) * k2;
    u1 = v1 / bd.b11;
    u2 = (v2 - bd.b21 * u1) / bd.b22;
    o->u1 = u1;
    o->u2 = u2;
    o->s1 = s1;
    o->s2 = s2;
    o->k1 = k1;
    o->k2 = k2;
    o->k10 = k10;
    o->k20 = k20;
    o->k1_min = a * k2 + b;
    o->k1_max = k1_max;
    o->sigma = sigma;
    o->eps = eps;
    o->d11 = D[0];
    o->d12 = D[1];
    o->d21 = D[2];
    o->d22 = D[3];
    o->lambda_max = kh_lambda_max(D[0], D[1], D[2], D[3]);
    o->F1 = bd.F1;
    o->F2 = bd.F2;
    o->h1 = h1;
    o->h2 = h2;
    o->failing = kh_feasible(D[0], D[1], D[2], D[3], &o->failing_value);
    o->pad = 0;
    return KH_LAW_OK;
}

int kh_safe_command(double u1, double u2, double limit, double *o1, double *o2)
{
    int flag = KH_SAT_NONE;
    if (!(isfinite(u1) && isfinite(u2))) {
        *o1 = 0.0;
        *o2 = 0.0;
        return KH_SAT_NONFINITE;
    }
    if (fabs(u1) > limit) {
        u1 = copysign(limit, u1);
        flag = KH_SAT_CLAMPED;
    }
    if (fabs(u2) > limit) {
        u2 = copysign(limit, u2);
        flag = KH_SAT_CLAMPED;
    }
    *o1 = u1;
    *o2 = u2;
    return flag;
}

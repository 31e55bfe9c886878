/*
 * The kiln SMC law (Palmieri et al. 2019, sections 2-3) in double precision.
 *
 * The same equations, in the same order of floating-point operations, as the Python
 * core (controller/law/kiln.py, cone.py, output.py), so that the two give the same
 * heat commands to rounding.  Pure: no I/O, no heap, no global state.
 */
#ifndef KH_LAW_H
#define KH_LAW_H

#include <stdint.h>

/* Which majorant D the design uses (design.bound). */
enum { KH_BOUND_EQ29 = 0, KH_BOUND_STRUCTURED = 1 };

/* A saturating ramp of |e|: lo below e_lo, hi above e_hi, linear between. */
typedef struct {
    double lo, hi, e_lo, e_hi;
    int32_t on; /* 1 or 2: the channel whose error drives it */
    int32_t pad;
} kh_ramp;

/* Everything the law needs, from the validated configuration (the parameter file). */
typedef struct {
    /* plant model at the estimate: eq. 43's constants (Coeffs) */
    double Tamb, a1, a2, A, B, C;
    double cmin, cmax;
    double eta[2], phi[2];
    kh_ramp sigma, eps;
    double sigma_override; /* NaN: none */
    double command_limit_W;
    int32_t bound;
    int32_t pad;
} kh_design;

/* One evaluation of the law (the fields of ControlOutput). */
typedef struct {
    double u1, u2, s1, s2, k1, k2, k10, k20, k1_min, k1_max, sigma, eps;
    double d11, d12, d21, d22, lambda_max, F1, F2, h1, h2;
    int32_t failing;   /* KH_FEAS_*: the first failing condition of eq. 25, 0 when feasible */
    int32_t pad;
    double failing_value;
} kh_out;

/* The conditions of eq. 25, in the order the Python core checks them. */
enum {
    KH_FEAS_OK = 0,
    KH_FEAS_D11 = 1,
    KH_FEAS_D22 = 2,
    KH_FEAS_LAMBDA = 3,
    KH_FEAS_INVPOS = 4
};

/* Results of kh_law_step. */
enum { KH_LAW_OK = 0, KH_LAW_BELOW_ZERO = 1, KH_LAW_DIV_ZERO = 2 };

/* Flags of kh_safe_command (controller/law/output.py). */
enum { KH_SAT_NONE = 0, KH_SAT_CLAMPED = 1, KH_SAT_NONFINITE = 2 };

const char *kh_feas_name(int32_t failing);
double kh_ramp_eval(const kh_ramp *r, double e);
double kh_c_hat(const kh_design *d);
double kh_rel(const kh_design *d);
double kh_lambda_max(double d11, double d12, double d21, double d22);
int32_t kh_feasible(double d11, double d12, double d21, double d22, double *value);
/* D at the state: returns KH_LAW_BELOW_ZERO for a state at or below absolute zero. */
int kh_majorant_at(const kh_design *d, double x1, double x2, double D[4]);
/* u = B^-1 (xd' - f - Gamma k) at the state, references and rates (KilnSMC.step). */
int kh_law_step(const kh_design *d, double x1, double x2, double r1, double r2,
                double r1_dot, double r2_dot, kh_out *out);
int kh_safe_command(double u1, double u2, double limit, double *o1, double *o2);

#endif

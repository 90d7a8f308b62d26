/*
 * The Gauss-Newton iterations of the inner loop (Problem 3) in one C call.
 *
 * The same algorithm as controllers.nmpc.Nmpc._solve_gauss_newton, operation for operation:
 * per iteration, the casadi function nmpc_lin (the QP of the step at the clipped guess), one
 * DAQP solve (dropping the state and slip-angle rows when they are infeasible), then a
 * backtracking line search on the cost with nmpc_evaluate; at the end, the evaluation of the
 * returned sequence (cost, predicted states, terminal value, excess over (8)). It is compiled
 * together with the casadi-generated C code of the two functions (controllers.codegen) and
 * calls DAQP through the C entry points of the installed daqp package, whose addresses the
 * caller passes (controllers.nmpc). Nothing is allocated here: the caller owns all memory.
 *
 * The DAQP structures below are those of daqp 0.11 (csrc/include/types.h, api.h); the caller
 * checks the installed version, and compares one solve with daqp.solve before using this.
 */
#include <math.h>
#include <string.h>

typedef long long int casadi_int;

typedef struct {
    int n, m, ms;
    double *H, *f, *A, *bupper, *blower;
    int *sense;
    int *break_points;
    int nh;
    int problem_type;
} gn_daqp_problem;

typedef struct {
    double *x, *lam;
    double fval, soft_slack;
    int exitflag, iter, nodes;
    double solve_time, setup_time;
} gn_daqp_result;

typedef struct {
    double primal_tol, dual_tol, zero_tol, pivot_tol, progress_tol;
    int cycle_tol, iter_limit;
    double fval_bound, eps_prox, eta_prox, rho_soft, rel_subopt, abs_subopt, sing_tol,
        refactor_tol, time_limit, w_soft;
    int eq_reduction, presolve;
} gn_daqp_settings;

/* room beyond the declared settings: daqp_default_settings can never write past them */
typedef union {
    gn_daqp_settings s;
    char room[512];
} gn_settings_room;

typedef void (*gn_quadprog)(gn_daqp_result *, gn_daqp_problem *, gn_daqp_settings *);
typedef void (*gn_default_settings)(gn_daqp_settings *);

int nmpc_lin(const double **arg, double **res, casadi_int *iw, double *w, int mem);
int nmpc_lin_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);
int nmpc_evaluate(const double **arg, double **res, casadi_int *iw, double *w, int mem);
int nmpc_evaluate_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw,
                       casadi_int *sz_w);

/* status codes (controllers.nmpc.InnerStatus, in _C_STATUS's order) */
enum { GN_OPTIMAL = 0, GN_ITERATION_LIMIT = 1, GN_STATE_SOFTENED = 2, GN_FALLBACK = 3 };

/* The doubles and integers of casadi's work memory (the larger of the two functions'). */
int gn_work(casadi_int *n_w, casadi_int *n_iw) {
    casadi_int a, r, iw1, w1, iw2, w2;
    if (nmpc_lin_work(&a, &r, &iw1, &w1) || nmpc_evaluate_work(&a, &r, &iw2, &w2)) return 1;
    *n_w = w1 > w2 ? w1 : w2;
    *n_iw = iw1 > iw2 ? iw1 : iw2;
    return 0;
}

/* Python's max(a, b) and min(a, b): the first unless the second is larger (smaller). */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }
/* numpy's maximum and minimum: a NaN in either gives NaN. */
static double np_max(double a, double b) { return (a != a || b != b) ? a + b : (a >= b ? a : b); }
static double np_min(double a, double b) { return (a != a || b != b) ? a + b : (a <= b ? a : b); }

/*
 * The envelope's bounds of the inputs and of their changes (Nmpc._limits, the same operations).
 *
 * veh: [F_x_min, F_x_max, delta_f_min, delta_f_max, m, tau2, the scale of delta_f];
 * lim: [F_min, F_max, F_rate, delta_rate, has u_prev (0/1), u_prev F, u_prev delta_f].
 * Writes lo/hi[0 .. n_u) (the inputs, within (t + 1) rate steps of u_prev) and the last n_r
 * entries (the changes, +-rate).
 */
static void gn_bounds(const int *dims, const double *veh, const double *lim, double *lo,
                      double *hi) {
    const int n_u = dims[0], n_g = dims[1], n_r = dims[2], m_all = n_u + n_g;
    const double m = veh[4], tau2 = veh[5];
    const double lo_F = py_max(lim[0], veh[0]) / m, lo_d = veh[2];
    const double hi_F = py_max(py_min(lim[1], veh[1]) / m, lo_F), hi_d = py_max(veh[3], lo_d);
    const double step_F = lim[2] / m * tau2, step_d = lim[3] * tau2;
    int i;
    for (i = 0; i < n_u; ++i) {
        const int force = (i % 2 == 0);
        double l = force ? lo_F : lo_d, u = force ? hi_F : hi_d;
        if (lim[4] != 0.0) {
            const double p = force ? lim[5] / m : lim[6] / veh[6];
            const double reach = (double)(i / 2 + 1) * (force ? step_F : step_d);
            l = np_max(l, p - reach);
            u = np_min(u, p + reach);
            if (l > u) l = u = (p > u) ? p - reach : p + reach;
        }
        lo[i] = l;
        hi[i] = u;
    }
    for (i = 0; i < n_r; ++i) {
        const double rate = (i % 2 == 0) ? step_F : step_d;
        lo[m_all - n_r + i] = -rate;
        hi[m_all - n_r + i] = rate;
    }
}

/*
 * Solve one inner step.
 *
 * dims: [n_u, n_g, n_r, h, max_iterations]; n_u = 2h decision variables, n_g constrained
 * outputs (the last n_r of which are the input changes).
 * x0 (3), U (n_u; in: the initial guess, out: the solution), Z (3 (h + 1)), lo/hi
 * (n_u + n_g: the bounds of [U; G(U)]), xs_lo/xs_hi (3 h: (8) on xhat(1..h)).
 * out: [cost r^T r, terminal value, excess over (8), iterations, status]; X (3 h).
 * buf: doubles for the QP (see the layout below); sense: n_u + n_g ints; w, iw: casadi's.
 * veh, lim: the envelope's limits at this step (gn_bounds), which first set lo/hi; lim NULL:
 * lo/hi as given.
 * Returns 0, or 1 when a casadi function failed (the caller falls back).
 */
int gn_solve(const int *dims, double tolerance, const double *x0, double *U, const double *Z,
             double *lo, double *hi, const double *xs_lo, const double *xs_hi,
             double *out, double *X, double *buf, int *sense, double *w, casadi_int *iw,
             void *quadprog_ptr, void *default_settings_ptr, const double *veh,
             const double *lim) {
    const int n_u = dims[0], n_g = dims[1], n_r = dims[2], max_it = dims[4];
    const int m = n_u + n_g;
    gn_quadprog quadprog = (gn_quadprog)quadprog_ptr;
    double *H = buf, *g = H + n_u * n_u, *A = g + n_u, *Arow = A + n_g * n_u,
           *lower = Arow + n_g * n_u, *upper = lower + m, *Uc = upper + m, *d = Uc + n_u,
           *lam = d + n_u, *trial = lam + m, *kl = trial + n_u, *ku = kl + n_u + n_r,
           *rows = ku + n_u + n_r, *cost = rows + n_r * n_u, *tv = cost + 1, *excess = tv + 1;
    gn_settings_room room;
    gn_daqp_settings *settings = &room.s;
    gn_daqp_result res;
    gn_daqp_problem qp;
    int status = GN_OPTIMAL, iteration, i, j, evaluated = 0;
    ((gn_default_settings)default_settings_ptr)(settings);
    if (lim != NULL) gn_bounds(dims, veh, lim, lo, hi);
    for (iteration = 1; iteration <= max_it; ++iteration) {
        const double *a_lin[5] = {x0, U, Z, lo, hi};
        double *r_lin[7] = {H, g, A, lower, upper, Uc, cost};
        double c, step, slope, dmax;
        if (nmpc_lin(a_lin, r_lin, iw, w, 0)) return 1;
        memcpy(U, Uc, sizeof(double) * n_u);
        c = cost[0];
        for (i = 0; i < n_g; ++i) /* casadi's column-major A as DAQP's rows */
            for (j = 0; j < n_u; ++j) Arow[i * n_u + j] = A[j * n_g + i];
        memset(sense, 0, sizeof(int) * m);
        qp = (gn_daqp_problem){n_u, m, n_u, H, g, Arow, upper, lower, sense, NULL, 0, 0};
        res = (gn_daqp_result){d, lam, 0, 0, 0, 0, 0, 0, 0};
        quadprog(&res, &qp, settings);
        if (res.exitflag < 1) { /* (8) infeasible from here: the inputs' bounds and rates only */
            memcpy(kl, lower, sizeof(double) * n_u);
            memcpy(ku, upper, sizeof(double) * n_u);
            memcpy(kl + n_u, lower + m - n_r, sizeof(double) * n_r);
            memcpy(ku + n_u, upper + m - n_r, sizeof(double) * n_r);
            memcpy(rows, Arow + (n_g - n_r) * n_u, sizeof(double) * n_r * n_u);
            memset(sense, 0, sizeof(int) * (n_u + n_r));
            qp = (gn_daqp_problem){n_u, n_u + n_r, n_u, H, g, rows, ku, kl, sense, NULL, 0, 0};
            res = (gn_daqp_result){d, lam, 0, 0, 0, 0, 0, 0, 0};
            quadprog(&res, &qp, settings);
            status = GN_STATE_SOFTENED;
            if (res.exitflag < 1) {
                out[3] = iteration;
                out[4] = GN_FALLBACK;
                return 0;
            }
        }
        if (max_it == 1) { /* real-time iteration: one full step */
            for (i = 0; i < n_u; ++i) U[i] += d[i];
            evaluated = 0;
            break;
        }
        /* backtracking on the cost (Gauss-Newton is a descent direction) */
        step = 1.0;
        slope = 0.0;
        for (i = 0; i < n_u; ++i) slope += g[i] * d[i];
        while (step > 1e-4) {
            const double *a_ev[5] = {x0, trial, Z, xs_lo, xs_hi};
            double *r_ev[4] = {cost, X, tv, excess};
            for (i = 0; i < n_u; ++i) trial[i] = U[i] + step * d[i];
            if (nmpc_evaluate(a_ev, r_ev, iw, w, 0)) return 1;
            if (cost[0] <= c + 1e-4 * step * slope) break;
            step *= 0.5;
        }
        memcpy(U, trial, sizeof(double) * n_u);
        evaluated = 1;
        dmax = 0.0;
        for (i = 0; i < n_u; ++i) dmax = fabs(d[i]) > dmax ? fabs(d[i]) : dmax;
        if (step * dmax < tolerance) break;
    }
    if (iteration > max_it) {
        iteration = max_it;
        if (status == GN_OPTIMAL) status = GN_ITERATION_LIMIT;
    }
    for (i = 0; i < n_u; ++i)
        if (!isfinite(U[i])) {
            out[3] = iteration;
            out[4] = GN_FALLBACK;
            return 0;
        }
    if (!evaluated) {
        const double *a_ev[5] = {x0, U, Z, xs_lo, xs_hi};
        double *r_ev[4] = {cost, X, tv, excess};
        if (nmpc_evaluate(a_ev, r_ev, iw, w, 0)) return 1;
    }
    out[0] = cost[0];
    out[1] = tv[0];
    out[2] = excess[0];
    out[3] = iteration;
    out[4] = status;
    return 0;
}

/* The doubles gn_solve's buf needs. */
int gn_buffer_size(const int *dims) {
    const int n_u = dims[0], n_g = dims[1], n_r = dims[2], m = n_u + n_g;
    return n_u * n_u + n_u + 2 * n_g * n_u + 2 * m + 2 * n_u + m + n_u + 2 * (n_u + n_r) +
           n_r * n_u + 3;
}

/* Exact target-mode search over every leaf of a linear model tree, one state at a time.

   For a state x, its target r and a leaf l with model y' = C x' + b, J is
       sum_j w_j |x'_j - x_j| + beta sum_i v_i (y'_i - r_i)^2
   over the leaf's closed box (float32, already cut to the input bounds); immutable features
   stay at x. Per state: every leaf's lower bound (the weighted L1 distance to its box plus
   beta sum_i v_i times the squared distance of 0 from the interval of e_i = y'_i - r_i over
   the box; each term's minimum over the box, so their sum is below J everywhere in it),
   then leaves solved exactly in order of bound until no bound is below the k-th best J.
   A leaf is solved by a primal active-set method in float64 (the same method as
   lmtcfe_jax.solve.active_set, from the box point nearest x); the point returned is
   rounded to float32 inside the box, and its J evaluated there in float64.

   States are split into contiguous blocks over threads; a state's result depends on
   nothing but its own inputs. Built by setup.py as lmtcfe_jax._native and called from the
   compiled program as an XLA FFI custom call (lmtcfe_target_search_ffi, registered by
   lmtcfe_jax.native). */

#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "xla_ffi.h"

/* fmax/fmin without their NaN rules, which keep gcc from inlining them (no NaN reaches
   the kernel: explain replaces non-finite rows before the search). */
#define MAX(a, b) ((a) > (b) ? (a) : (b))
#define MIN(a, b) ((a) < (b) ? (a) : (b))

/* Leaves whose e_i(d0) are summed together in registers. */
#define LEAF_BLOCK 8

#define MAX_M 32
#define MAX_N 32

typedef struct {
    int S, m, n, L, k, max_steps;
    const float *x, *r;                 /* (S, m), (S, n) */
    const float *lower, *upper;         /* (L, m) closed boxes within the input bounds */
    const uint8_t *leaf_ok;             /* (L,) */
    const float *coef, *intercept;      /* (L, n, m), (L, n) */
    const float *w, *v, *change_tol;    /* (m,), (n,), (m,) */
    const uint8_t *immutable;           /* (m,) */
    double beta;
    /* per leaf, shared: */
    double *hessian;                    /* (L, m, m) 2 beta C^T V C */
    double *descent_gain, *descent_shrink;  /* (L, m) coordinate descent's 2 beta / H_jj, w_j / H_jj (0: H_jj = 0) */
    double *columns, *weighted_columns;     /* (L, m, n) C_ij and v_i C_ij, column j contiguous */
    double *out_low, *out_high;         /* (n, L) b + range of C x' over the box's mutable features */
    double *lowerT, *upperT;            /* (m, L) */
    double *closed;                     /* (L,) 0 for a real leaf whose mutable box is non-empty, else inf */
    int L8;                             /* L rounded up to a multiple of LEAF_BLOCK */
    double *coefT, *interceptT;         /* (n, m, L8), (n, L8), zero past L */
    double *axis_price;                 /* (n, L8) min over mutable j of w_j / |V_i^1/2 C_ij| (inf: none) */
    int any_immutable;
    double root_v[MAX_N];               /* v_i^1/2 */
    /* outputs */
    float *x_cf;                        /* (S, k, m) */
    int32_t *leaf_out;                  /* (S, k) */
    float *objective;                   /* (S, k) */
    uint8_t *any_feasible;              /* (S,) */
    int32_t *counts;                    /* (S, 3) bounds refined at the nearest point, after descent; leaves solved */
    int bounds_only;                    /* stop after the interval bounds (to time them) */
} Search;

/* Lower Cholesky factor of the f x f matrix a (row-major, stride f) in place, with the
   inverse of each diagonal entry on the diagonal; 0 if not positive definite. */
static int cholesky(double *a, int f) {
    for (int j = 0; j < f; j++) {
        double s = a[j * f + j];
        for (int p = 0; p < j; p++) s -= a[j * f + p] * a[j * f + p];
        if (!(s > 0)) return 0;
        double inverse = 1 / sqrt(s);   /* kept on the diagonal: the solves multiply */
        a[j * f + j] = inverse;
        for (int i = j + 1; i < f; i++) {
            double t = a[i * f + j];
            for (int p = 0; p < j; p++) t -= a[i * f + p] * a[j * f + p];
            a[i * f + j] = t * inverse;
        }
    }
    return 1;
}

static void cholesky_solve(const double *factor, int f, const double *b, double *out) {
    double y[MAX_M];
    for (int i = 0; i < f; i++) {
        double t = b[i];
        for (int p = 0; p < i; p++) t -= factor[i * f + p] * y[p];
        y[i] = t * factor[i * f + i];
    }
    for (int i = f - 1; i >= 0; i--) {
        double t = y[i];
        for (int p = i + 1; p < f; p++) t -= factor[p * f + i] * out[p];
        out[i] = t * factor[i * f + i];
    }
}

/* A leaf's problem for one state: the box as offsets from x and e0 = C x + b - r. */
typedef struct {
    const float *coef;        /* (n, m) */
    const double *hessian;    /* (m, m) */
    const double *descent_gain, *descent_shrink;  /* (m,) */
    const double *columns, *weighted_columns;     /* (m, n) */
    double dl[MAX_M], du[MAX_M], e0[MAX_N];
} LeafProblem;

/* f(d) = sum_j w_j |d_j| + beta sum_i v_i (e0_i + (C d)_i)^2 */
static double leaf_objective(const Search *s, const float *coef, const double *e0, const double *d) {
    double total = 0;
    for (int j = 0; j < s->m; j++) total += s->w[j] * fabs(d[j]);
    double out = 0;
    for (int i = 0; i < s->n; i++) {
        double e = e0[i];
        for (int j = 0; j < s->m; j++) e += coef[i * s->m + j] * d[j];
        out += s->v[i] * e * e;
    }
    return total + s->beta * out;
}

/* The free block's Newton point: H_FF t_F = rhs_F, with a tiny ridge (the block is singular
   when more features are free than there are outputs) and two refinements against the
   exact system. Fills t on the free coordinates. */
static void free_block_solve(int m, const double *hessian, const int *free_idx, int f, const double *rhs,
                             double *t) {
    double block[MAX_M * MAX_M], factor[MAX_M * MAX_M], sol[MAX_M], res[MAX_M], corr[MAX_M];
    double scale = 0;
    for (int a = 0; a < f; a++) {
        for (int b = 0; b < f; b++) block[a * f + b] = hessian[free_idx[a] * m + free_idx[b]];
        scale = MAX(scale, fabs(block[a * f + a]));
    }
    double ridge = 1e-12 * (1 + scale);
    for (;;) {
        memcpy(factor, block, sizeof(double) * f * f);
        for (int a = 0; a < f; a++) factor[a * f + a] += ridge;
        if (cholesky(factor, f)) break;
        ridge *= 100;
    }
    cholesky_solve(factor, f, rhs, sol);
    for (int round = 0; round < 2; round++) {
        for (int a = 0; a < f; a++) {
            double t2 = rhs[a];
            for (int b = 0; b < f; b++) t2 -= block[a * f + b] * sol[b];
            res[a] = t2;
        }
        cholesky_solve(factor, f, res, corr);
        for (int a = 0; a < f; a++) sol[a] += corr[a];
    }
    for (int a = 0; a < f; a++) t[free_idx[a]] = sol[a];
}

/* Minimiser d (m,) of f over dl <= d <= du: the primal active-set method. The working set
   pins coordinates at a bound or at 0; every other coordinate keeps its sign, so f is
   quadratic on the free ones and each step goes to the free block's exact minimiser,
   stopped by the first bound or zero crossing (which is then pinned); at a working-set
   optimum the pinned coordinate whose move lowers f most is released. */
static void solve_leaf(const Search *s, const LeafProblem *p, double *d) {
    const int m = s->m, n = s->n;
    const double *hessian = p->hessian, *dl = p->dl, *du = p->du, *e0 = p->e0;
    const float *coef = p->coef;
    double grad0[MAX_M], sign[MAX_M], t[MAX_M], step[MAX_M], limit[MAX_M], rhs[MAX_M], start[MAX_M];
    int pinned[MAX_M], free_idx[MAX_M];
    double max_w = 0;
    for (int j = 0; j < m; j++) {
        double g = 0;
        for (int i = 0; i < n; i++) g += coef[i * m + j] * s->v[i] * e0[i];
        grad0[j] = 2 * s->beta * g;
        /* The start's working set: coordinates at 0 or at a bound (to a relative 1e-9 of the
           box's span or of the change tolerance) are pinned there. */
        double span = du[j] - dl[j], eps = 1e-9 * MAX(span < 1e30 ? span : 0.0, s->change_tol[j]);
        d[j] = MIN(MAX(d[j], dl[j]), du[j]);
        if (fabs(d[j]) <= eps && dl[j] <= 0 && du[j] >= 0) d[j] = 0;
        else if (d[j] <= dl[j] + eps) d[j] = dl[j];
        else if (d[j] >= du[j] - eps) d[j] = du[j];
        pinned[j] = d[j] == 0 || d[j] == dl[j] || d[j] == du[j];
        start[j] = d[j];
        sign[j] = d[j] > 0 ? 1 : d[j] < 0 ? -1 : 0;
        max_w = MAX(max_w, s->w[j]);
    }
    const double tol = 1e-10 * (1 + max_w);
    for (int it = 0; it < s->max_steps; it++) {
        int f = 0;
        for (int j = 0; j < m; j++) {
            t[j] = d[j];
            if (!pinned[j]) free_idx[f++] = j;
        }
        if (f) {
            for (int a = 0; a < f; a++) {
                int j = free_idx[a];
                double r = -s->w[j] * sign[j] - grad0[j];
                for (int p = 0; p < m; p++)
                    if (pinned[p]) r -= hessian[j * m + p] * d[p];
                rhs[a] = r;
            }
            free_block_solve(m, hessian, free_idx, f, rhs, t);
        }
        /* Ratio test: free coordinates stay in the box and on their side of zero. */
        double alpha = 1;
        int blocking = -1;
        for (int a = 0; a < f; a++) {
            int j = free_idx[a];
            step[j] = t[j] - d[j];
            double low = sign[j] > 0 ? MAX(dl[j], 0.0) : dl[j];
            double high = sign[j] < 0 ? MIN(du[j], 0.0) : du[j];
            limit[j] = step[j] < 0 ? low : high;
            if (step[j] != 0) {
                double ratio = MAX((limit[j] - d[j]) / step[j], 0.0);
                if (ratio < alpha) { alpha = ratio; blocking = j; }
            }
        }
        for (int a = 0; a < f; a++) {
            int j = free_idx[a];
            d[j] += alpha * step[j];
        }
        if (blocking >= 0) {
            d[blocking] = limit[blocking];
            pinned[blocking] = 1;
            for (int a = 0; a < f; a++) {
                int j = free_idx[a];
                if (d[j] != 0) sign[j] = d[j] > 0 ? 1 : -1;
            }
            continue;
        }
        /* A working-set optimum: release the pinned coordinate that lowers f fastest. */
        double worst = tol;
        int release = -1;
        double release_sign = 0;
        for (int j = 0; j < m; j++) {
            if (!pinned[j]) continue;
            double force = -grad0[j];
            for (int p = 0; p < m; p++) force -= hessian[j * m + p] * d[p];
            double up_cost = d[j] >= 0 ? s->w[j] : -s->w[j];
            double down_cost = d[j] <= 0 ? s->w[j] : -s->w[j];
            double up = d[j] < du[j] ? force - up_cost : 0;
            double down = d[j] > dl[j] ? -force - down_cost : 0;
            double viol = MAX(up, down);
            if (viol > worst) {
                worst = viol;
                release = j;
                release_sign = d[j] != 0 ? (d[j] > 0 ? 1 : -1) : (up >= down ? 1 : -1);
            }
        }
        if (release < 0) break;
        pinned[release] = 0;
        sign[release] = release_sign;
    }
    /* A step cap reached while cycling: never return worse than the start. */
    if (leaf_objective(s, coef, e0, d) > leaf_objective(s, coef, e0, start)) memcpy(d, start, sizeof(double) * m);
}

static void precompute_leaves(Search *s) {
    const int m = s->m, n = s->n, L = s->L;
    for (int l = 0; l < L; l++) {
        const float *c = s->coef + (size_t)l * n * m;
        for (int a = 0; a < m; a++)
            for (int b = 0; b < m; b++) {
                double h = 0;
                for (int i = 0; i < n; i++) h += (double)c[i * m + a] * s->v[i] * c[i * m + b];
                s->hessian[((size_t)l * m + a) * m + b] = 2 * s->beta * h;
            }
        for (int j = 0; j < m; j++) {
            double hjj = s->hessian[((size_t)l * m + j) * m + j];
            s->descent_gain[(size_t)l * m + j] = hjj > 0 ? 2 * s->beta / hjj : 0;
            s->descent_shrink[(size_t)l * m + j] = hjj > 0 ? s->w[j] / hjj : 0;
        }
        for (int i = 0; i < n; i++) {
            double low = s->intercept[l * n + i], high = low;
            for (int j = 0; j < m; j++) {
                double cij = c[i * m + j];
                if (s->immutable[j] || cij == 0) continue;
                double a = cij * s->lower[l * m + j], b = cij * s->upper[l * m + j];
                low += MIN(a, b);
                high += MAX(a, b);
            }
            s->out_low[(size_t)i * L + l] = low;
            s->out_high[(size_t)i * L + l] = high;
        }
        int closed = s->leaf_ok[l];
        for (int j = 0; j < m; j++) {
            s->lowerT[(size_t)j * L + l] = s->lower[l * m + j];
            s->upperT[(size_t)j * L + l] = s->upper[l * m + j];
            closed &= s->immutable[j] || s->lower[l * m + j] <= s->upper[l * m + j];
        }
        s->closed[l] = closed ? 0.0 : INFINITY;
        for (int i = 0; i < n; i++) {
            double price = INFINITY;
            for (int j = 0; j < m; j++) {
                double a = s->root_v[i] * fabs((double)c[i * m + j]);
                s->coefT[((size_t)i * m + j) * s->L8 + l] = c[i * m + j];
                if (!s->immutable[j] && a > 0) price = MIN(price, s->w[j] / a);
            }
            s->axis_price[(size_t)i * s->L8 + l] = price;
            for (int j = 0; j < m; j++) {
                s->columns[((size_t)l * m + j) * n + i] = c[i * m + j];
                s->weighted_columns[((size_t)l * m + j) * n + i] = (double)s->v[i] * c[i * m + j];
            }
            s->interceptT[(size_t)i * s->L8 + l] = s->intercept[l * n + i];
        }
    }
}

/* (price, room) pairs in order of price: m <= 8 by a branch-free sorting network (the
   prices' order is data-dependent: an insertion sort's branches mispredict), padded with
   +inf prices of no room; larger m by insertion. Returns how many entries to read. */
#define EXCHANGE(a, b)                                                        \
    do {                                                                      \
        double pa = price[a], pb = price[b], ra = room[a], rb = room[b];      \
        int swap = pb < pa;                                                   \
        price[a] = swap ? pb : pa; price[b] = swap ? pa : pb;                 \
        room[a] = swap ? rb : ra; room[b] = swap ? ra : rb;                   \
    } while (0)

static int sort_by_price(double *price, double *room, int m) {
    if (m <= 8) {
        for (int j = m; j < 8; j++) { price[j] = INFINITY; room[j] = 0; }
        EXCHANGE(0, 2); EXCHANGE(1, 3); EXCHANGE(4, 6); EXCHANGE(5, 7);
        EXCHANGE(0, 4); EXCHANGE(1, 5); EXCHANGE(2, 6); EXCHANGE(3, 7);
        EXCHANGE(0, 1); EXCHANGE(2, 3); EXCHANGE(4, 5); EXCHANGE(6, 7);
        EXCHANGE(2, 4); EXCHANGE(3, 5);
        EXCHANGE(1, 4); EXCHANGE(3, 6);
        EXCHANGE(1, 2); EXCHANGE(3, 4); EXCHANGE(5, 6);
        return m;
    }
    for (int j = 1; j < m; j++) {
        double pj = price[j], rj = room[j];
        int a = j;
        while (a > 0 && price[a - 1] > pj) { price[a] = price[a - 1]; room[a] = room[a - 1]; a--; }
        price[a] = pj;
        room[a] = rj;
    }
    return m;
}

/* min over dl <= d <= du of sum_j w_j |d_j| + q (e_u + c_u . d)^2, exactly (q > 0). From d0,
   the box point nearest 0 (every move beyond it costs w_j per unit), the coordinates fill
   the residual in order of price w_j / |c_j|, each until its price meets the marginal gain
   2 q |residual left| (as lmtcfe_jax.problem._one_output_minimum). */
static double one_output_minimum(int m, const float *w, double e_u, const double *c_u, const double *dl,
                                 const double *du, double q) {
    double d0[MAX_M], price[MAX_M], room[MAX_M];
    double residual = e_u, cost = 0;
    for (int j = 0; j < m; j++) {
        d0[j] = MIN(MAX(0.0, dl[j]), du[j]);
        residual += c_u[j] * d0[j];
        cost += w[j] * fabs(d0[j]);
    }
    const double size = fabs(residual);
    for (int j = 0; j < m; j++) {
        double towards = (residual > 0 ? -1 : 1) * (c_u[j] > 0 ? 1 : -1);
        double rj = c_u[j] == 0 ? 0 : (towards > 0 ? du[j] - d0[j] : d0[j] - dl[j]) * fabs(c_u[j]);
        room[j] = rj;
        price[j] = rj > 0 ? w[j] / fabs(c_u[j]) : 0;
    }
    int count = sort_by_price(price, room, m);
    double filled = 0, moved = 0;
    for (int a = 0; a < count; a++) {   /* past the residual's size, used is 0 */
        double used = MIN(MAX(size - price[a] / (2 * q) - filled, 0.0), room[a]);
        cost += price[a] * used;
        filled += room[a];
        moved += used;
    }
    double left = size - moved;
    return cost + q * left * left;
}

static void leaf_problem(const Search *s, int leaf, const float *x, const float *r, LeafProblem *p) {
    const int m = s->m, n = s->n;
    p->coef = s->coef + (size_t)leaf * n * m;
    p->hessian = s->hessian + (size_t)leaf * m * m;
    p->descent_gain = s->descent_gain + (size_t)leaf * m;
    p->descent_shrink = s->descent_shrink + (size_t)leaf * m;
    p->columns = s->columns + (size_t)leaf * m * n;
    p->weighted_columns = s->weighted_columns + (size_t)leaf * m * n;
    const float *lo = s->lower + (size_t)leaf * m, *hi = s->upper + (size_t)leaf * m;
    for (int j = 0; j < m; j++) {
        p->dl[j] = s->immutable[j] ? 0.0 : (double)lo[j] - x[j];
        p->du[j] = s->immutable[j] ? 0.0 : (double)hi[j] - x[j];
    }
    for (int i = 0; i < n; i++) {
        double e = (double)s->intercept[(size_t)leaf * n + i] - r[i];
        for (int j = 0; j < m; j++) e += (double)p->coef[i * m + j] * x[j];
        p->e0[i] = e;
    }
}

/* The one-output bound along the unit u = V^1/2 e(d) / |V^1/2 e(d)|: for any u,
   sum_i v_i e_i^2 >= (u . V^1/2 e)^2, so J >= the one-output minimum in that direction.
   Exact at the optimum when d is the optimum. */
static double bound_along(const Search *s, const LeafProblem *p, const double *d) {
    const int m = s->m, n = s->n;
    double u[MAX_N], c_u[MAX_M], norm = 0, e_u = 0;
    for (int i = 0; i < n; i++) {
        double e = p->e0[i];
        for (int j = 0; j < m; j++) e += p->coef[i * m + j] * d[j];
        u[i] = s->root_v[i] * e;
        norm += u[i] * u[i];
    }
    norm = sqrt(norm) + 1e-300;
    for (int j = 0; j < m; j++) c_u[j] = 0;
    for (int i = 0; i < n; i++) {
        double ui = u[i] / norm * s->root_v[i];   /* u_i V_i^1/2 */
        e_u += ui * p->e0[i];
        for (int j = 0; j < m; j++) c_u[j] += ui * p->coef[i * m + j];
    }
    return one_output_minimum(m, s->w, e_u, c_u, p->dl, p->du, s->beta);
}

/* Sweeps of exact coordinate descent on the leaf problem from d (in place): a point near
   the optimum, for the refined bound and as the active set's start. */
static void coordinate_descent(const Search *s, const LeafProblem *p, double *d, int sweeps) {
    const int m = s->m, n = s->n;
    double e[MAX_N];
    for (int i = 0; i < n; i++) {
        double t = p->e0[i];
        for (int j = 0; j < m; j++) t += p->coef[i * m + j] * d[j];
        e[i] = t;
    }
    for (int sweep = 0, moving = 1; sweep < sweeps && moving; sweep++) {
        moving = 0;   /* a sweep that moves no coordinate by a thousandth of its change tolerance ends it */
        for (int j = 0; j < m; j++) {
            if (p->descent_gain[j] == 0) continue;
            const double *column = p->columns + j * n, *weighted = p->weighted_columns + j * n;
            double g = 0;   /* d/dd_j of sum_i v_i e_i^2, over 2 */
            for (int i = 0; i < n; i++) g += weighted[i] * e[i];
            double free = d[j] - p->descent_gain[j] * g, shrink = p->descent_shrink[j];
            double next = free > shrink ? free - shrink : free < -shrink ? free + shrink : 0.0;
            next = MIN(MAX(next, p->dl[j]), p->du[j]);
            double change = next - d[j];
            if (change == 0) continue;
            for (int i = 0; i < n; i++) e[i] += column[i] * change;
            d[j] = next;
            moving |= fabs(change) > 1e-3 * s->change_tol[j];
        }
    }
}

/* One output: the exact minimiser of sum_j w_j |d_j| + beta v (e0 + c.d)^2 over the box
   (the coordinates used in order of price, as in one_output_minimum): d (m,). */
static void one_output_minimiser(const Search *s, const LeafProblem *p, double *d) {
    const int m = s->m;
    double price[MAX_M], room[MAX_M], towards[MAX_M], scale[MAX_M];
    int order[MAX_M];
    double residual = s->root_v[0] * p->e0[0];
    for (int j = 0; j < m; j++) {
        d[j] = MIN(MAX(0.0, p->dl[j]), p->du[j]);
        residual += s->root_v[0] * p->coef[j] * d[j];
    }
    const double size = fabs(residual);
    for (int j = 0; j < m; j++) {
        double c = s->root_v[0] * p->coef[j];
        towards[j] = (residual > 0 ? -1 : 1) * (c > 0 ? 1 : -1);
        scale[j] = fabs(c);
        room[j] = c == 0 ? 0 : (towards[j] > 0 ? p->du[j] - d[j] : d[j] - p->dl[j]) * scale[j];
        price[j] = room[j] > 0 ? s->w[j] / scale[j] : 0;
        int a = j;   /* insertion by price: m is small where one output is explained */
        while (a > 0 && price[order[a - 1]] > price[j]) { order[a] = order[a - 1]; a--; }
        order[a] = j;
    }
    double filled = 0;
    for (int a = 0; a < m; a++) {
        int j = order[a];
        double used = MIN(MAX(size - price[j] / (2 * s->beta) - filled, 0.0), room[j]);
        if (used > 0) d[j] = MIN(MAX(d[j] + towards[j] * used / scale[j], p->dl[j]), p->du[j]);
        filled += room[j];
    }
}

/* A binary min-heap of (bound, leaf), ties to the lower leaf. */
typedef struct { double bound; int leaf; } Entry;

static int entry_less(Entry a, Entry b) { return a.bound < b.bound || (a.bound == b.bound && a.leaf < b.leaf); }

static void sift_down(Entry *heap, int size, int i) {
    Entry e = heap[i];
    for (;;) {
        int c = 2 * i + 1;
        if (c >= size) break;
        if (c + 1 < size && entry_less(heap[c + 1], heap[c])) c++;
        if (!entry_less(heap[c], e)) break;
        heap[i] = heap[c];
        i = c;
    }
    heap[i] = e;
}

static Entry heap_pop(Entry *heap, int *size) {
    Entry top = heap[0];
    heap[0] = heap[--(*size)];
    sift_down(heap, *size, 0);
    return top;
}

/* Per-thread scratch. */
typedef struct {
    double *bound;    /* (L,) */
    Entry *heap;      /* (L,) */
    uint8_t *tier;    /* (L,) how far each leaf's bound has been refined */
    double *start;    /* (L, m) coordinate-descent points of refined leaves */
    double *shift;    /* (n, L) outputs' part fixed by immutable features */
    double *near;     /* (m, L) each box's point nearest x */
    double *interval, *axis;   /* (L,), (L8,) the output term's two bounds */
} Scratch;

/* Bounds are tightened lazily, only for the leaf that is lowest: the interval bound of every
   leaf, then (tier 1) the one-output bound along V^1/2 e at the box point nearest x, then
   (tier 2) along V^1/2 e after coordinate descent, then (tier 3) the exact solve. Each is
   a valid lower bound, shrunk by a relative 1e-12 for float64 rounding. */
#define REFINE_SWEEPS 8
#define SLACK (1 - 1e-12)

/* One state: bounds of every leaf, then exact solves, lowest bound first, until no bound
   is below the k-th best J. */
static void search_state(const Search *s, int state, Scratch *w) {
    const int m = s->m, n = s->n, L = s->L, k = s->k;
    const float *x = s->x + (size_t)state * m, *r = s->r + (size_t)state * n;
    double *bound = w->bound, *shift = w->shift;
    for (int l = 0; l < L; l++) bound[l] = s->closed[l];
    if (s->any_immutable) {   /* immutable features: x_j in the box, and C_ij x_j fixed */
        for (int i = 0; i < n; i++)
            for (int l = 0; l < L; l++) shift[(size_t)i * L + l] = 0;
        for (int j = 0; j < m; j++) {
            if (!s->immutable[j]) continue;
            const double *lo = s->lowerT + (size_t)j * L, *hi = s->upperT + (size_t)j * L;
            for (int l = 0; l < L; l++) {
                if (!(lo[l] <= x[j] && x[j] <= hi[l])) bound[l] = INFINITY;
                for (int i = 0; i < n; i++) shift[(size_t)i * L + l] += (double)s->coef[((size_t)l * n + i) * m + j] * x[j];
            }
        }
    }
    /* Loops over the leaves, without branches, that the compiler vectorises: the distance to
       each box (from x to its nearest point, kept), then the larger of two bounds on the
       output term beyond it. The interval bound: each e_i^2's minimum over the box. The
       axis bound: moving past the nearest point d0 costs at least price_i per unit of
       |V_i^1/2 e_i| removed (price_i the cheapest mutable feature's w_j / |V_i^1/2 C_ij|),
       so J >= distance + min_t price_i t + beta (s_i - t)^2, s_i = |V_i^1/2 e_i(d0)|, a
       Huber function of s_i, for each output i. */
    const int L8 = s->L8;
    double *near = w->near, *interval = w->interval, *axis = w->axis;
    for (int l = 0; l < L; l++) interval[l] = axis[l] = 0;
    for (int j = 0; j < m; j++) {
        const double *lo = s->lowerT + (size_t)j * L, *hi = s->upperT + (size_t)j * L;
        double *nj = near + (size_t)j * L8;   /* zero past L */
        const double xj = x[j], wj = s->w[j];
        if (s->immutable[j]) {
            for (int l = 0; l < L; l++) nj[l] = xj;
            continue;
        }
        for (int l = 0; l < L; l++) {
            double point = MIN(MAX(xj, lo[l]), hi[l]);
            nj[l] = point;
            bound[l] += wj * fabs(point - xj);
        }
    }
    const double q = s->beta, quarter = 1 / (4 * q);
    for (int i = 0; i < n; i++) {
        const double *low = s->out_low + (size_t)i * L, *high = s->out_high + (size_t)i * L;
        const double *fixed = shift + (size_t)i * L, *b = s->interceptT + (size_t)i * L8;
        const double *price = s->axis_price + (size_t)i * L8, *c_i = s->coefT + (size_t)i * m * L8;
        const double ri = r[i], weight = q * s->v[i], root_v = s->root_v[i];
        for (int l = 0; l < L; l++) {
            double above = low[l] + fixed[l] - ri, below = ri - high[l] - fixed[l];
            double gap = MAX(MAX(above, below), 0.0);
            interval[l] += weight * gap * gap;
        }
        /* e_i at the nearest points, a block of leaves at a time in registers. */
        for (int l0 = 0; l0 < L8; l0 += LEAF_BLOCK) {
            double e[LEAF_BLOCK];
            for (int t = 0; t < LEAF_BLOCK; t++) e[t] = b[l0 + t] - ri;
            for (int j = 0; j < m; j++) {
                const double *c = c_i + (size_t)j * L8 + l0, *nj = near + (size_t)j * L8 + l0;
                for (int t = 0; t < LEAF_BLOCK; t++) e[t] += c[t] * nj[t];
            }
            for (int t = 0; t < LEAF_BLOCK; t++) {
                double size = root_v * fabs(e[t]), p = price[l0 + t];
                double huber = 2 * q * size <= p ? q * size * size : p * size - p * p * quarter;
                axis[l0 + t] = MAX(axis[l0 + t], huber);
            }
        }
    }
    for (int l = 0; l < L; l++) bound[l] += MAX(interval[l], axis[l]);
    int size = 0;
    for (int l = 0; l < L; l++) {
        if (!(bound[l] < INFINITY)) continue;
        w->tier[l] = 0;
        w->heap[size++] = (Entry){bound[l] * SLACK, l};
    }
    for (int i = size / 2 - 1; i >= 0; i--) sift_down(w->heap, size, i);
    s->any_feasible[state] = (uint8_t)(size > 0);
    if (s->bounds_only) size = 0;

    float *best_x = s->x_cf + (size_t)state * k * m;
    int32_t *best_leaf = s->leaf_out + (size_t)state * k;
    float *best_j = s->objective + (size_t)state * k;
    double best_exact[64];       /* the k best J in float64 */
    for (int q = 0; q < k; q++) {
        best_leaf[q] = -1;
        best_j[q] = INFINITY;
        best_exact[q] = INFINITY;
        for (int j = 0; j < m; j++) best_x[q * m + j] = NAN;
    }
    int32_t *counts = s->counts + (size_t)state * 3;
    counts[0] = counts[1] = counts[2] = 0;
    LeafProblem p;
    while (size > 0 && w->heap[0].bound < best_exact[k - 1]) {
        const Entry top = w->heap[0];
        const int leaf = top.leaf;
        double *start = w->start + (size_t)leaf * m;
        leaf_problem(s, leaf, x, r, &p);
        /* One output: the nearest-point bound is the leaf's optimum, solved in closed form. */
        if (w->tier[leaf] < (n == 1 ? 1 : 2)) {
            if (w->tier[leaf] == 0) {
                for (int j = 0; j < m; j++) start[j] = MIN(MAX(0.0, p.dl[j]), p.du[j]);
            } else {
                coordinate_descent(s, &p, start, REFINE_SWEEPS);
            }
            counts[w->tier[leaf]]++;
            w->tier[leaf]++;
            w->heap[0].bound = MAX(top.bound, bound_along(s, &p, start) * SLACK);   /* it stays, maybe lower */
            sift_down(w->heap, size, 0);
            continue;
        }
        heap_pop(w->heap, &size);
        double d[MAX_M];
        if (n == 1) {
            one_output_minimiser(s, &p, d);
        } else {
            memcpy(d, start, sizeof(double) * m);
            solve_leaf(s, &p, d);
        }
        counts[2]++;
        /* Round to float32 inside the box; features that barely moved stay at x. */
        float point[MAX_M];
        double moved[MAX_M];
        for (int j = 0; j < m; j++) {
            float v = fabs(d[j]) <= s->change_tol[j] ? x[j] : (float)(x[j] + d[j]);
            float low = (float)(x[j] + p.dl[j]), high = (float)(x[j] + p.du[j]);
            v = v < low ? low : v > high ? high : v;
            point[j] = v;
            moved[j] = (double)v - x[j];
        }
        double value = leaf_objective(s, p.coef, p.e0, moved);
        if (!(value < best_exact[k - 1])) continue;
        int q = k - 1;
        while (q > 0 && best_exact[q - 1] > value) {
            best_exact[q] = best_exact[q - 1];
            best_j[q] = best_j[q - 1];
            best_leaf[q] = best_leaf[q - 1];
            memcpy(best_x + q * m, best_x + (q - 1) * m, sizeof(float) * m);
            q--;
        }
        best_exact[q] = value;
        best_j[q] = (float)value;
        best_leaf[q] = leaf;
        memcpy(best_x + q * m, point, sizeof(float) * m);
    }
}

typedef struct {
    const Search *search;
    int begin, end;
    int failed;
} Block;

static void *run_block(void *arg) {
    Block *b = (Block *)arg;
    const Search *s = b->search;
    Scratch w = {malloc(sizeof(double) * s->L), malloc(sizeof(Entry) * s->L), malloc(s->L),
                 malloc(sizeof(double) * (size_t)s->L * s->m), calloc((size_t)s->L * s->n, sizeof(double)),
                 calloc((size_t)s->L8 * s->m, sizeof(double)), malloc(sizeof(double) * s->L),
                 malloc(sizeof(double) * s->L8)};
    if (!w.bound || !w.heap || !w.tier || !w.start || !w.shift || !w.near || !w.interval || !w.axis) {
        b->failed = 1;
    } else {
        for (int state = b->begin; state < b->end; state++) search_state(s, state, &w);
    }
    free(w.bound);
    free(w.heap);
    free(w.tier);
    free(w.start);
    free(w.shift);
    free(w.near);
    free(w.interval);
    free(w.axis);
    return NULL;
}

/* Returns 0 on success, 1 for sizes out of range, 2 when memory or threads ran out. */
int lmtcfe_target_search(int S, int m, int n, int L, int k, int max_steps, int threads, int bounds_only,
                         const float *x, const float *r, const float *lower, const float *upper,
                         const uint8_t *leaf_ok, const float *coef, const float *intercept,
                         const float *w, const float *v, const float *change_tol, const uint8_t *immutable,
                         float beta, float *x_cf, int32_t *leaf_out, float *objective, uint8_t *any_feasible,
                         int32_t *counts) {
    if (m < 1 || m > MAX_M || n < 1 || n > MAX_N || k < 1 || k > 64 || L < 1 || S < 0) return 1;
    Search s = {.S = S, .m = m, .n = n, .L = L, .k = k, .max_steps = max_steps, .x = x, .r = r, .lower = lower,
                .upper = upper, .leaf_ok = leaf_ok, .coef = coef, .intercept = intercept, .w = w, .v = v,
                .change_tol = change_tol, .immutable = immutable, .beta = beta, .x_cf = x_cf,
                .leaf_out = leaf_out, .objective = objective, .any_feasible = any_feasible, .counts = counts,
                .bounds_only = bounds_only};
    s.hessian = malloc(sizeof(double) * (size_t)L * m * m);
    s.out_low = malloc(sizeof(double) * (size_t)L * n);
    s.out_high = malloc(sizeof(double) * (size_t)L * n);
    s.lowerT = malloc(sizeof(double) * (size_t)L * m);
    s.upperT = malloc(sizeof(double) * (size_t)L * m);
    s.closed = malloc(sizeof(double) * (size_t)L);
    s.L8 = (L + LEAF_BLOCK - 1) / LEAF_BLOCK * LEAF_BLOCK;
    s.coefT = calloc((size_t)n * m * s.L8, sizeof(double));
    s.interceptT = calloc((size_t)n * s.L8, sizeof(double));
    s.axis_price = calloc((size_t)n * s.L8, sizeof(double));
    s.columns = malloc(sizeof(double) * (size_t)L * m * n);
    s.weighted_columns = malloc(sizeof(double) * (size_t)L * m * n);
    s.descent_gain = malloc(sizeof(double) * (size_t)L * m);
    s.descent_shrink = malloc(sizeof(double) * (size_t)L * m);
    for (int j = 0; j < m; j++) s.any_immutable |= immutable[j] != 0;
    for (int i = 0; i < n; i++) s.root_v[i] = sqrt((double)v[i]);
    int status = 0;
    if (!s.hessian || !s.out_low || !s.out_high || !s.lowerT || !s.upperT || !s.closed || !s.descent_gain
        || !s.descent_shrink || !s.coefT || !s.interceptT || !s.axis_price || !s.columns
        || !s.weighted_columns) {
        status = 2;
    } else {
        precompute_leaves(&s);
        if (threads < 1) threads = 1;
        if (threads > S) threads = S > 0 ? S : 1;
        Block blocks[256];
        pthread_t ids[256];
        int joined[256] = {0};
        if (threads > 256) threads = 256;
        for (int t = 0; t < threads; t++)
            blocks[t] = (Block){&s, (int)((int64_t)S * t / threads), (int)((int64_t)S * (t + 1) / threads), 0};
        for (int t = 1; t < threads; t++) {
            joined[t] = pthread_create(&ids[t], NULL, run_block, &blocks[t]) == 0;
            if (!joined[t]) run_block(&blocks[t]);   /* no thread: this one does it */
        }
        run_block(&blocks[0]);
        for (int t = 1; t < threads; t++)
            if (joined[t]) pthread_join(ids[t], NULL);
        for (int t = 0; t < threads; t++)
            if (blocks[t].failed) status = 2;
    }
    free(s.hessian);
    free(s.out_low);
    free(s.out_high);
    free(s.lowerT);
    free(s.upperT);
    free(s.closed);
    free(s.descent_gain);
    free(s.descent_shrink);
    free(s.coefT);
    free(s.interceptT);
    free(s.axis_price);
    free(s.columns);
    free(s.weighted_columns);
    return status;
}

/* The XLA FFI handler. Arguments: x (S, m), r (S, n), lower, upper (L, m) float32,
   leaf_ok (L,) uint8, coef (L, n, m), intercept (L, n), w (m,), v (n,), change_tol (m,)
   float32, immutable (m,) uint8, beta () float32, and int32 (4,) k, max_steps, threads,
   bounds_only. Results: x_cf (S, k, m) float32, leaf (S, k) int32, J (S, k) float32,
   any_feasible (S,) uint8, counts (S, 3) int32. */
static void *buffer_data(void *const *list, int i) { return ((const XLA_FFI_Buffer *)list[i])->data; }
static int64_t buffer_dim(void *const *list, int i, int axis) { return ((const XLA_FFI_Buffer *)list[i])->dims[axis]; }

XLA_FFI_Error *lmtcfe_target_search_ffi(XLA_FFI_CallFrame *frame) {
    const XLA_FFI_Api *api = frame->api;
    if (frame->extension_start && frame->extension_start->type == XLA_FFI_Extension_Metadata) {
        /* XLA asks which API version the handler speaks: the caller's own. */
        XLA_FFI_Metadata *metadata = ((XLA_FFI_Metadata_Extension *)frame->extension_start)->metadata;
        metadata->api_version = (XLA_FFI_Api_Version){sizeof(XLA_FFI_Api_Version), NULL,
                                                      api->api_version.major_version, api->api_version.minor_version};
        metadata->traits = 0;
        return NULL;
    }
    void *const *in = frame->args.args, *const *out = frame->rets.rets;
    if (frame->args.size != 13 || frame->rets.size != 5) {
        XLA_FFI_Error_Create_Args error = {sizeof(error), NULL, "lmtcfe_target_search: expected 13 arguments and 5 results",
                                           XLA_FFI_Error_Code_INVALID_ARGUMENT};
        return api->XLA_FFI_Error_Create(&error);
    }
    const int32_t *param = buffer_data(in, 12);
    int status = lmtcfe_target_search(
        (int)buffer_dim(in, 0, 0), (int)buffer_dim(in, 0, 1), (int)buffer_dim(in, 1, 1), (int)buffer_dim(in, 5, 0),
        param[0], param[1], param[2], param[3], buffer_data(in, 0), buffer_data(in, 1), buffer_data(in, 2),
        buffer_data(in, 3), buffer_data(in, 4), buffer_data(in, 5), buffer_data(in, 6), buffer_data(in, 7),
        buffer_data(in, 8), buffer_data(in, 9), buffer_data(in, 10), *(const float *)buffer_data(in, 11),
        buffer_data(out, 0), buffer_data(out, 1), buffer_data(out, 2), buffer_data(out, 3), buffer_data(out, 4));
    if (!status) return NULL;
    XLA_FFI_Error_Create_Args error = {
        sizeof(error), NULL,
        status == 1 ? "lmtcfe_target_search: sizes out of range (m, n <= 32, k <= 64)" : "lmtcfe_target_search: out of memory",
        status == 1 ? XLA_FFI_Error_Code_INVALID_ARGUMENT : XLA_FFI_Error_Code_RESOURCE_EXHAUSTED};
    return api->XLA_FFI_Error_Create(&error);
}

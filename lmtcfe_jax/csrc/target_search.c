/* Exact search over every leaf of a linear model tree, one state at a time.

   For a state x, its target r and a leaf l with model y' = C x' + b, J is
       sum_j w_j |x'_j - x_j| + beta sum_i v_i (y'_i - r_i)^2
   over the leaf's closed box (float32, already cut to the input bounds); immutable features
   stay at x. Per state: every leaf's lower bound (the weighted L1 distance to its box plus
   beta sum_i v_i times the squared distance of 0 from the interval of e_i = y'_i - r_i over
   the box; each term's minimum over the box, so their sum is below J everywhere in it),
   then leaves solved exactly in order of bound until no bound is below the k-th best J.
   Leaf bounds are themselves computed lazily, a block of LEAF_BLOCK consecutive leaves
   (neighbours in the tree) at a time: a block's bound (the distance to the hull of its
   leaves' boxes plus the interval term of the hull of their output ranges) is below every
   bound in it, so a block whose bound is not below the k-th best J is never opened.
   A leaf is solved by a primal active-set method in float64 (the same method as
   lmtcfe_jax.solve.active_set, from the box point nearest x); the point returned is
   rounded to float32 inside the box, and its J evaluated there in float64.

   With a hard requirement on the output error e = y' - r, J is the weighted L1 distance
   alone, subject to, per state:
   - the hard band (requirement BAND): e_lower_i <= e_i <= e_upper_i for every output i,
     with the band's bounds (below) and its LP per leaf (the bounded dual simplex of
     lmtcfe_jax.minimal_change.solve_band_lps);
   - minimal change (CHANGE): e_i in [lo_q, hi_q] for at least one of 2n intervals q (output
     q mod n up, then down; an empty interval where a change is not asked), each a
     fractional knapsack per leaf, solved in closed form (as
     lmtcfe_jax.minimal_change.solve_change).

   States are dealt to threads a few at a time; a state's result depends on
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

/* Leaves bounded together: a block of consecutive leaves (neighbours in the tree), as
   HALVES vectors of 4 doubles (GCC/Clang vector extensions: AVX where built with it,
   pairs of SSE2 registers otherwise). */
#define LEAF_BLOCK 8
#define HALVES (LEAF_BLOCK / 4)
typedef double v4d __attribute__((vector_size(32)));
typedef int64_t v4i __attribute__((vector_size(32)));

static inline v4d splat(double a) { return (v4d){a, a, a, a}; }
static inline v4d select(v4i mask, v4d a, v4d b) { return (v4d)(((v4i)a & mask) | ((v4i)b & ~mask)); }
static inline v4d vmax(v4d a, v4d b) { return select(a > b, a, b); }
static inline v4d vmin(v4d a, v4d b) { return select(a < b, a, b); }
static inline v4d vabs(v4d a) { return (v4d)((v4i)a & (v4i){INT64_MAX, INT64_MAX, INT64_MAX, INT64_MAX}); }

#define MAX_M 32
#define MAX_N 32

enum { NONE = 0, BAND = 1, CHANGE = 2 };
enum { SEARCH = 0, EVERY_LEAF = 1, TWICE = 2 };   /* bounds_only */

typedef struct {
    int S, m, n, L, k, max_steps;
    const float *x, *r;                 /* (S, m), (S, n) */
    const float *lower, *upper;         /* (L, m) closed boxes within the input bounds */
    const uint8_t *leaf_ok;             /* (L,) */
    const float *coef, *intercept;      /* (L, n, m), (L, n) */
    const float *w, *v, *change_tol;    /* (m,), (n,), (m,) */
    const uint8_t *immutable;           /* (m,) */
    int num_immutable, immutable_index[MAX_M];   /* the immutable features */
    double beta;
    /* The hard requirement (NONE: the paper's objective): per state, the band's error bounds
       (S, n), or minimal change's intervals (S, 2n), within the output bounds. */
    int requirement, lp_max_pivots;
    const float *e_lower, *e_upper;
    double lp_tolerance, lp_pivot_tolerance;
    /* per leaf, shared: */
    double *hessian;                    /* (L, m, m) 2 beta C^T V C */
    double *inverse_curvature, *descent_shrink;  /* (L, m) coordinate descent's 1 / H_jj, w_j / H_jj (0: H_jj = 0) */
    /* Block-major leaf tables, B blocks of LEAF_BLOCK leaves (the last padded, closed): */
    int B;
    double *box_low, *box_high;         /* (B, m, LEAF_BLOCK) */
    double *block_coef;                 /* (B, n, m, LEAF_BLOCK) C_ij */
    double *block_intercept;            /* (B, n, LEAF_BLOCK) */
    double *out_low, *out_high;         /* (B, n, LEAF_BLOCK) b + range of C x' over the box's mutable features */
    double *axis_price;                 /* (B, n, LEAF_BLOCK) min over mutable j of w_j / |V_i^1/2 C_ij| (inf: none) */
    double *band_price;                 /* (B, n, LEAF_BLOCK) min over mutable j of w_j / |C_ij| (inf: none) */
    double *closed;                     /* (B, LEAF_BLOCK) 0 for a real leaf whose mutable box is non-empty, else inf */
    /* each block's hull, blocks last: */
    double *hull_low, *hull_high;       /* (m, B) */
    double *hull_out_low, *hull_out_high;  /* (n, B) the range of C x' + b over all of any open leaf's box */
    double *hull_closed;                /* (B,) 0 if the block has an open leaf, else inf */
    double root_v[MAX_N];               /* v_i^1/2 */
    /* outputs */
    float *x_cf;                        /* (S, k, m) */
    int32_t *leaf_out;                  /* (S, k) */
    float *objective;                   /* (S, k) */
    uint8_t *any_feasible;              /* (S,) */
    int32_t *counts;                    /* (S, 4) leaves bounded; bounds refined at the nearest point, after descent;
                                           leaves solved */
    int bounds_only;                    /* EVERY_LEAF: bound every leaf and stop (to time the bound pass);
                                           TWICE: search, each bound computed twice (to time the search's own) */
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
    const double *inverse_curvature, *descent_shrink;  /* (m,) */
    double dl[MAX_M], du[MAX_M], d0[MAX_M], e0[MAX_N];   /* d0: the box point nearest x */
} LeafProblem;

static double weighted_distance(const Search *s, const double *d) {
    double total = 0;
    for (int j = 0; j < s->m; j++) total += s->w[j] * fabs(d[j]);
    return total;
}

/* f(d) = sum_j w_j |d_j| + beta sum_i v_i (e0_i + (C d)_i)^2 */
static double leaf_objective(const Search *s, const float *coef, const double *e0, const double *d) {
    double total = weighted_distance(s, d);
    double out = 0;
    for (int i = 0; i < s->n; i++) {
        double e = e0[i];
        for (int j = 0; j < s->m; j++) e += coef[i * s->m + j] * d[j];
        out += s->v[i] * e * e;
    }
    return total + s->beta * out;
}

/* grad0 = 2 beta C^T V e0, the output term's gradient at d = 0: (m,). */
static void output_gradient(const Search *s, const LeafProblem *p, double *grad0) {
    const int m = s->m, n = s->n;
    for (int j = 0; j < m; j++) grad0[j] = 0;
    for (int i = 0; i < n; i++) {
        const double weighted = 2 * s->beta * s->v[i] * p->e0[i];
        for (int j = 0; j < m; j++) grad0[j] += p->coef[i * m + j] * weighted;
    }
}

/* The free block's Newton point: H_FF t_F = rhs_F, with a tiny ridge (the block is singular
   when more features are free than there are outputs) and up to two refinements against the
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
    double size = 0;
    for (int a = 0; a < f; a++) size = MAX(size, fabs(rhs[a]));
    for (int round = 0; round < 2; round++) {   /* refined only where the residual is not float64 rounding */
        double worst = 0;
        for (int a = 0; a < f; a++) {
            double t2 = rhs[a];
            for (int b = 0; b < f; b++) t2 -= block[a * f + b] * sol[b];
            res[a] = t2;
            worst = MAX(worst, fabs(t2));
        }
        if (worst <= 1e-14 * size) break;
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
    const int m = s->m;
    const double *hessian = p->hessian, *dl = p->dl, *du = p->du, *e0 = p->e0;
    const float *coef = p->coef;
    double grad0[MAX_M], sign[MAX_M], t[MAX_M], step[MAX_M], limit[MAX_M], rhs[MAX_M], start[MAX_M];
    int pinned[MAX_M], free_idx[MAX_M];
    double max_w = 0;
    output_gradient(s, p, grad0);
    for (int j = 0; j < m; j++) {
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

#define AT(b, row, t) (((size_t)(b) * (row)) * LEAF_BLOCK + (t))   /* (B, rows, LEAF_BLOCK) row 0 */

static void precompute_leaves(Search *s) {
    const int m = s->m, n = s->n, L = s->L, B = s->B;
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
            s->inverse_curvature[(size_t)l * m + j] = hjj > 0 ? 1 / hjj : 0;
            s->descent_shrink[(size_t)l * m + j] = hjj > 0 ? s->w[j] / hjj : 0;
        }
    }
    /* Block-major tables; padded leaves are closed, their entries 0. */
    for (int blk = 0; blk < B; blk++) {
        for (int i = 0; i < n; i++) {
            s->hull_out_low[(size_t)i * B + blk] = INFINITY;
            s->hull_out_high[(size_t)i * B + blk] = -INFINITY;
        }
        for (int j = 0; j < m; j++) {
            s->hull_low[(size_t)j * B + blk] = INFINITY;
            s->hull_high[(size_t)j * B + blk] = -INFINITY;
        }
        int any_open = 0;
        for (int t = 0; t < LEAF_BLOCK; t++) {
            const int l = blk * LEAF_BLOCK + t;
            if (l >= L) {
                s->closed[AT(blk, 1, t)] = INFINITY;
                continue;
            }
            const float *c = s->coef + (size_t)l * n * m;
            int open = s->leaf_ok[l];
            for (int j = 0; j < m; j++) {
                s->box_low[AT(blk, m, t) + (size_t)j * LEAF_BLOCK] = s->lower[l * m + j];
                s->box_high[AT(blk, m, t) + (size_t)j * LEAF_BLOCK] = s->upper[l * m + j];
                open &= s->immutable[j] || s->lower[l * m + j] <= s->upper[l * m + j];
            }
            s->closed[AT(blk, 1, t)] = open ? 0.0 : INFINITY;
            for (int i = 0; i < n; i++) {
                const size_t at = AT(blk, n, t) + (size_t)i * LEAF_BLOCK;
                double low = s->intercept[l * n + i], high = low, full_low = low, full_high = low, price = INFINITY;
                double unit_price = INFINITY;
                for (int j = 0; j < m; j++) {
                    double cij = c[i * m + j], rate = s->root_v[i] * fabs(cij);
                    s->block_coef[(AT(blk, n * m, t)) + ((size_t)i * m + j) * LEAF_BLOCK] = cij;
                    if (cij == 0) continue;   /* (an open box may be unbounded) */
                    double a = cij * s->lower[l * m + j], b = cij * s->upper[l * m + j];
                    full_low += MIN(a, b);
                    full_high += MAX(a, b);
                    if (s->immutable[j]) continue;
                    low += MIN(a, b);
                    high += MAX(a, b);
                    if (rate > 0) price = MIN(price, s->w[j] / rate);
                    unit_price = MIN(unit_price, s->w[j] / fabs(cij));
                }
                s->block_intercept[at] = s->intercept[l * n + i];
                s->out_low[at] = low;
                s->out_high[at] = high;
                s->axis_price[at] = price;
                s->band_price[at] = unit_price;
                if (open) {   /* immutable features move over the box here: the hull holds for any x_j in it */
                    s->hull_out_low[(size_t)i * B + blk] = MIN(s->hull_out_low[(size_t)i * B + blk], full_low);
                    s->hull_out_high[(size_t)i * B + blk] = MAX(s->hull_out_high[(size_t)i * B + blk], full_high);
                }
            }
            if (!open) continue;
            any_open = 1;
            for (int j = 0; j < m; j++) {
                s->hull_low[(size_t)j * B + blk] = MIN(s->hull_low[(size_t)j * B + blk], s->lower[l * m + j]);
                s->hull_high[(size_t)j * B + blk] = MAX(s->hull_high[(size_t)j * B + blk], s->upper[l * m + j]);
            }
        }
        s->hull_closed[blk] = any_open ? 0.0 : INFINITY;
        if (!any_open) {   /* finite placeholders: the block's bound is inf either way */
            for (int j = 0; j < m; j++) s->hull_low[(size_t)j * B + blk] = s->hull_high[(size_t)j * B + blk] = 0;
            for (int i = 0; i < n; i++) s->hull_out_low[(size_t)i * B + blk] = s->hull_out_high[(size_t)i * B + blk] = 0;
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

/* min over dl <= d <= du of sum_j w_j |d_j| + q (e_u + c_u . d)^2, exactly (q > 0), given
   the residual e_u + c_u . d0 at d0. From d0,
   the box point nearest 0 (every move beyond it costs w_j per unit), the coordinates fill
   the residual in order of price w_j / |c_j|, each until its price meets the marginal gain
   2 q |residual left| (as lmtcfe_jax.problem._one_output_minimum). */
static double one_output_minimum(int m, const float *w, double residual, const double *c_u, const double *dl,
                                 const double *du, const double *d0, double q) {
    double price[MAX_M], room[MAX_M];
    double cost = 0;
    for (int j = 0; j < m; j++) cost += w[j] * fabs(d0[j]);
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

/* A leaf's problem for one state, but e0: the box and the leaf's tables. */
static void leaf_box(const Search *s, int leaf, const float *x, LeafProblem *p) {
    const int m = s->m, n = s->n;
    p->coef = s->coef + (size_t)leaf * n * m;
    p->hessian = s->hessian + (size_t)leaf * m * m;
    p->inverse_curvature = s->inverse_curvature + (size_t)leaf * m;
    p->descent_shrink = s->descent_shrink + (size_t)leaf * m;
    const float *lo = s->lower + (size_t)leaf * m, *hi = s->upper + (size_t)leaf * m;
    for (int j = 0; j < m; j++) {
        p->dl[j] = s->immutable[j] ? 0.0 : (double)lo[j] - x[j];
        p->du[j] = s->immutable[j] ? 0.0 : (double)hi[j] - x[j];
        p->d0[j] = MIN(MAX(0.0, p->dl[j]), p->du[j]);
    }
}

static void leaf_problem(const Search *s, int leaf, const float *x, const float *r, LeafProblem *p) {
    const int m = s->m, n = s->n;
    leaf_box(s, leaf, x, p);
    for (int i = 0; i < n; i++) {
        double e = (double)s->intercept[(size_t)leaf * n + i] - r[i];
        for (int j = 0; j < m; j++) e += (double)p->coef[i * m + j] * x[j];
        p->e0[i] = e;
    }
}

/* The one-output bound along the unit u = V^1/2 e(d) / |V^1/2 e(d)| (e_dir = e(d)): for
   any u, sum_i v_i e_i^2 >= (u . V^1/2 e)^2, so J >= the one-output minimum in that
   direction, from d0 (e_near = e(d0)). Exact at the optimum when d is the optimum. */
static double bound_along(const Search *s, const LeafProblem *p, const double *e_dir, const double *e_near) {
    const int m = s->m, n = s->n;
    double u[MAX_N], c_u[MAX_M], norm = 0, residual = 0;
    for (int i = 0; i < n; i++) {
        u[i] = s->root_v[i] * e_dir[i];
        norm += u[i] * u[i];
    }
    norm = sqrt(norm) + 1e-300;
    for (int j = 0; j < m; j++) c_u[j] = 0;
    for (int i = 0; i < n; i++) {
        double ui = u[i] / norm * s->root_v[i];   /* u_i V_i^1/2 */
        residual += ui * e_near[i];
        for (int j = 0; j < m; j++) c_u[j] += ui * p->coef[i * m + j];
    }
    return one_output_minimum(m, s->w, residual, c_u, p->dl, p->du, p->d0, s->beta);
}

/* e = e0 + C d (n,). */
static void errors_at(const Search *s, const LeafProblem *p, const double *d, double *e) {
    const int m = s->m, n = s->n;
    for (int i = 0; i < n; i++) {
        double t = p->e0[i];
        for (int j = 0; j < m; j++) t += p->coef[i * m + j] * d[j];
        e[i] = t;
    }
}

/* Sweeps of exact coordinate descent on the leaf problem from d (in place): a point near
   the optimum, for the refined bound and as the active set's start. The gradient of the
   output term, G = grad0 + H d, is kept up to date (each move adds a column of H: no
   dot product on the way from one coordinate to the next). */
static void coordinate_descent(const Search *s, const LeafProblem *p, double *d, int sweeps) {
    const int m = s->m;
    double gradient[MAX_M];
    output_gradient(s, p, gradient);
    for (int j = 0; j < m; j++)
        for (int k = 0; k < m; k++) gradient[k] += p->hessian[j * m + k] * d[j];
    for (int sweep = 0, moving = 1; sweep < sweeps && moving; sweep++) {
        moving = 0;   /* a sweep that moves no coordinate by a thousandth of its change tolerance ends it */
        for (int j = 0; j < m; j++) {   /* without branches (their outcomes are data: mispredicted) */
            double free = d[j] - p->inverse_curvature[j] * gradient[j], shrink = p->descent_shrink[j];
            double next = free - MIN(MAX(free, -shrink), shrink);   /* soft threshold; d_j where H_jj = 0 */
            next = MIN(MAX(next, p->dl[j]), p->du[j]);
            double change = next - d[j];
            const double *column = p->hessian + j * m;   /* H is symmetric */
            for (int k = 0; k < m; k++) gradient[k] += column[k] * change;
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
        d[j] = p->d0[j];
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

/* The fractional knapsack of moving g = g0 + c . (d - d0) into [lo, hi] within the box
   from the box point nearest x (d0): each coordinate's coefficient signed towards the
   interval (toward, unless NULL), its room in units of g and its price w_j / |c_j| (0
   without room), (m,) each; returns the shortfall at d0 (0 where g0 meets the interval). */
static double knapsack_setup(const Search *s, const double *c, double g0, double lo, double hi, const LeafProblem *p,
                             double *toward, double *room, double *price) {
    const int down = g0 > hi;
    for (int j = 0; j < s->m; j++) {
        const double cj = down ? -c[j] : c[j];
        double reach = cj > 0 ? p->du[j] - p->d0[j] : cj < 0 ? p->d0[j] - p->dl[j] : 0.0;
        room[j] = fabs(cj) * reach;
        price[j] = room[j] > 0 ? s->w[j] / fabs(cj) : 0.0;
        if (toward) toward[j] = cj;
    }
    return g0 < lo ? lo - g0 : down ? g0 - hi : 0.0;
}

/* The least weighted L1 cost, beyond d0, of moving g into [lo, hi] within the box: the
   coordinates in order of price (as lmtcfe_jax.minimal_change.knapsack_costs); +inf where
   the box has not the room. */
static double knapsack_cost(const Search *s, const double *c, double g0, double lo, double hi, const LeafProblem *p) {
    const int m = s->m;
    if (!(lo <= hi)) return INFINITY;
    if (lo <= g0 && g0 <= hi) return 0.0;
    double price[MAX_M], room[MAX_M], total = 0;
    const double shortfall = knapsack_setup(s, c, g0, lo, hi, p, NULL, room, price);
    for (int j = 0; j < m; j++) total += room[j];
    if (total < shortfall * (1 - 1e-9)) return INFINITY;   /* (a relative slack: the LP decides the edge) */
    int count = sort_by_price(price, room, m);
    double filled = 0, extra = 0;
    for (int a = 0; a < count; a++) {
        extra += price[a] * MIN(MAX(shortfall - filled, 0.0), room[a]);
        filled += room[a];
    }
    return extra;
}

/* The move of knapsack_cost: from d0, the coordinates in order of price (ties to the lower
   index, as lmtcfe_jax.minimal_change._knapsack_moves) fill the shortfall: d (m,). */
static void knapsack_move(const Search *s, const double *c, double g0, double lo, double hi, const LeafProblem *p,
                          double *d) {
    const int m = s->m;
    double toward[MAX_M], price[MAX_M], room[MAX_M];
    const double shortfall = knapsack_setup(s, c, g0, lo, hi, p, toward, room, price);
    int order[MAX_M], count = 0;
    for (int j = 0; j < m; j++) {
        d[j] = p->d0[j];
        if (!(room[j] > 0)) continue;
        int a = count++;   /* insertion by price: called once per explanation */
        while (a > 0 && price[order[a - 1]] > price[j]) { order[a] = order[a - 1]; a--; }
        order[a] = j;
    }
    double filled = 0;
    for (int a = 0; a < count && filled < shortfall; a++) {
        const int j = order[a];
        double used = MIN(shortfall - filled, room[j]);
        d[j] = MIN(MAX(p->d0[j] + (toward[j] > 0 ? 1 : -1) * used / fabs(toward[j]), p->dl[j]), p->du[j]);
        filled += used;
    }
}

/* Minimal change in a leaf, exactly: the distance to the box plus the least knapsack cost
   over the intervals q that e can reach, given e(d0) (e_near); the cheapest interval in
   *ask (the first of equal ones). Intervals whose shortfall at d0 times the cheapest price
   cannot beat ``enough`` (nor the cheapest so far) are skipped: +inf where none can. */
static double change_optimum(const Search *s, const LeafProblem *p, int leaf, const double *e_near,
                             const float *lo, const float *hi, double enough, int *ask) {
    const int m = s->m, n = s->n;
    const double distance = weighted_distance(s, p->d0);
    const double *unit_price = s->band_price + AT(leaf / LEAF_BLOCK, n, leaf % LEAF_BLOCK);
    double best = INFINITY;
    for (int q = 0; q < 2 * n; q++) {
        const int i = q % n;
        if (!(lo[q] <= hi[q])) continue;
        const double g = e_near[i], shortfall = MAX(MAX(lo[q] - g, g - hi[q]), 0.0);
        if (shortfall > 0 && !(distance + shortfall * unit_price[(size_t)i * LEAF_BLOCK] < MIN(best, enough))) continue;
        double c[MAX_M];
        for (int j = 0; j < m; j++) c[j] = p->coef[i * m + j];
        double cost = distance + knapsack_cost(s, c, g, lo[q], hi[q], p);
        if (cost < best) { best = cost; *ask = q; }
    }
    return best;
}

/* The band's relaxation in a leaf, a lower bound on its LP (as the pure-JAX search's
   _leaf_optima): the distance to the box plus the larger of the missed bands summed into
   one, weighted by how far each is missed at d0 (u . e >= sum_i u_i times the edge it
   must reach; with several outputs), and every output's band alone. Returns as soon as
   the bound reaches ``enough`` (the leaf cannot beat the k-th best D). g = e(d0). */
static double band_relaxation(const Search *s, const LeafProblem *p, const double *g, const float *e_lower,
                              const float *e_upper, double enough) {
    const int m = s->m, n = s->n;
    const double *d0 = p->d0;
    double combined[MAX_M] = {0}, distance = weighted_distance(s, d0), g_combined = 0, edge = 0;
    for (int i = 0; i < n; i++) {
        const double lo = e_lower[i], hi = e_upper[i];
        double u = lo > hi ? 0.0 : g[i] < lo ? s->v[i] * (lo - g[i]) : g[i] > hi ? -s->v[i] * (g[i] - hi) : 0.0;
        edge += u > 0 ? u * lo : u < 0 ? u * hi : 0.0;
        g_combined += u * g[i];
        for (int j = 0; j < m; j++) combined[j] += u * p->coef[i * m + j];
    }
    double bound = distance;
    if (n > 1) bound += knapsack_cost(s, combined, g_combined, edge, INFINITY, p);
    for (int i = 0; i < n && bound < enough; i++) {
        double c[MAX_M];
        for (int j = 0; j < m; j++) c[j] = p->coef[i * m + j];
        bound = MAX(bound, distance + knapsack_cost(s, c, g[i], e_lower[i], e_upper[i], p));
    }
    return bound;
}

/* The band's LP in a leaf: the nearest d (weighted L1) of the box with e_lower <= e0 +
   C d <= e_upper, by the bounded dual simplex of lmtcfe_jax.minimal_change.solve_band_lps
   (its steps, in float64): from d0 (every move's reduced cost w_j >= 0: dual feasible)
   the variables are the moves up p and down q from d0 and the errors s = e(d0) + C (p - q),
   the basis the errors at first; each pivot brings the most violated error (in output
   scales) to its band's edge by the move of least reduced cost per unit of it. Returns
   1 with d (m,) where optimal, 0 where no point of the box meets the band (or the pivots
   ran out). e_near = e(d0). */
#define MAX_COLUMNS (2 * MAX_M + MAX_N)

static int band_lp(const Search *s, const LeafProblem *p, const double *e_near, const float *e_lower,
                   const float *e_upper, double *d) {
    const int m = s->m, n = s->n, N = 2 * m + n;
    const double *d0 = p->d0;
    double low[MAX_COLUMNS], high[MAX_COLUMNS], scale[MAX_COLUMNS], reduced[MAX_COLUMNS];
    double tableau[MAX_N][MAX_COLUMNS], value[MAX_N], row_low[MAX_N], row_high[MAX_N], row_scale[MAX_N];
    uint8_t movable[MAX_COLUMNS], basic[MAX_COLUMNS], at_upper[MAX_COLUMNS];
    int basis[MAX_N];
    for (int j = 0; j < m; j++) {
        low[j] = low[m + j] = 0;
        high[j] = p->du[j] - d0[j];
        high[m + j] = d0[j] - p->dl[j];
        scale[j] = scale[m + j] = 1 / (double)s->w[j];
        reduced[j] = reduced[m + j] = s->w[j];
    }
    for (int i = 0; i < n; i++) {
        const int col = 2 * m + i;
        low[col] = row_low[i] = e_lower[i];
        high[col] = row_high[i] = e_upper[i];
        scale[col] = row_scale[i] = 1 / s->root_v[i];
        reduced[col] = 0;
        for (int j = 0; j < m; j++) {
            const double c = p->coef[i * m + j];
            tableau[i][j] = -c;
            tableau[i][m + j] = c;
        }
        for (int k = 0; k < n; k++) tableau[i][2 * m + k] = k == i;
        value[i] = e_near[i];
        basis[i] = col;
    }
    for (int j = 0; j < N; j++) {
        movable[j] = high[j] > low[j];
        basic[j] = j >= 2 * m;
        at_upper[j] = 0;
    }
    int optimal = 0;
    for (int pivot = 0;; pivot++) {
        int r = 0;
        double worst = -INFINITY, below_r = 0, above_r = 0;
        for (int i = 0; i < n; i++) {
            double below = (row_low[i] - value[i]) / row_scale[i], above = (value[i] - row_high[i]) / row_scale[i];
            double violation = MAX(below, above);
            if (violation > worst) { worst = violation; r = i; below_r = below; above_r = above; }
        }
        if (worst <= s->lp_tolerance) { optimal = 1; break; }
        if (pivot == s->lp_max_pivots) break;
        const int rising = below_r >= above_r;
        const double *row = tableau[r];
        double big = 0;
        for (int j = 0; j < N; j++) big = MAX(big, fabs(row[j]));
        big *= s->lp_pivot_tolerance;
        int entering = -1;
        double least = INFINITY;
        for (int j = 0; j < N; j++) {
            double alpha = rising ? -row[j] : row[j];   /* > 0: raising it moves the row its way */
            if (!movable[j] || basic[j] || !(at_upper[j] ? alpha < -big : alpha > big)) continue;
            double ratio = fabs(reduced[j]) / fabs(alpha);
            if (ratio < least) { least = ratio; entering = j; }
        }
        if (entering < 0) break;   /* no move can fix the row: the box does not meet the band */
        const int j = entering, leaving = basis[r];
        const double edge = rising ? row_low[r] : row_high[r], pivot_entry = row[j];
        const double step = (value[r] - edge) / pivot_entry;
        double new_row[MAX_COLUMNS];
        for (int c = 0; c < N; c++) new_row[c] = row[c] / pivot_entry;
        for (int i = 0; i < n; i++) {
            if (i == r) continue;
            const double factor = tableau[i][j];
            value[i] -= factor * step;
            for (int c = 0; c < N; c++) tableau[i][c] -= factor * new_row[c];
        }
        value[r] = (at_upper[j] ? high[j] : low[j]) + step;
        memcpy(tableau[r], new_row, sizeof(double) * N);
        const double reduced_j = reduced[j];
        for (int c = 0; c < N; c++) reduced[c] -= reduced_j * new_row[c];
        reduced[j] = 0;
        row_low[r] = low[j];
        row_high[r] = high[j];
        row_scale[r] = scale[j];
        basis[r] = j;
        basic[j] = 1;
        basic[leaving] = 0;
        at_upper[leaving] = !rising;
    }
    if (!optimal) return 0;
    double move[MAX_COLUMNS];
    for (int j = 0; j < N; j++) move[j] = at_upper[j] ? high[j] : low[j];
    for (int i = 0; i < n; i++) move[basis[i]] = value[i];
    for (int j = 0; j < m; j++) d[j] = MIN(MAX(d0[j] + move[j] - move[m + j], p->dl[j]), p->du[j]);
    return 1;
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

static void heap_push(Entry *heap, int *size, Entry e) {
    int i = (*size)++;
    while (i > 0) {
        int parent = (i - 1) / 2;
        if (!entry_less(e, heap[parent])) break;
        heap[i] = heap[parent];
        i = parent;
    }
    heap[i] = e;
}

/* Per-thread scratch. */
typedef struct {
    Entry *heap;      /* (B + L,) blocks as entries L + b */
    uint8_t *tier;    /* (L,) how far each leaf's bound has been refined */
    double *start;    /* (L, m) coordinate-descent points of refined leaves */
    double *block_bound, *block_missed;   /* (B,) each */
    double *e_near;        /* (n, B * LEAF_BLOCK) e(d0) of the opened blocks' leaves */
    uint8_t *ask;          /* (L,) minimal change: each solved leaf's cheapest interval */
} Scratch;

/* Bounds are tightened lazily, only for the entry that is lowest: a block's bound, then
   its leaves' interval and axis bounds, then (tier 1) the one-output bound along V^1/2 e
   at the box point nearest x, then (tier 2) along V^1/2 e after coordinate descent, then
   (tier 3) the exact solve. Each is a valid lower bound, shrunk by a relative 1e-12 for
   float64 rounding. */
#define REFINE_SWEEPS 8
#define SLACK (1 - 1e-12)

/* Every block's bound: the weighted L1 distance to the hull of its leaves' boxes (+inf
   where an immutable feature's value lies outside it) plus, in target mode, beta sum_i
   v_i times the squared distance of r_i from the hull of the leaves' output ranges; with
   the band, +inf where that range misses an output's band; with minimal change, +inf
   where it misses every interval. Loops over the blocks that the compiler vectorises. */
static void block_bounds(const Search *s, const float *x, const float *r, const float *e_lower,
                         const float *e_upper, double *bound, double *missed) {
    const int m = s->m, n = s->n, B = s->B;
    for (int b = 0; b < B; b++) bound[b] = s->hull_closed[b];
    for (int j = 0; j < m; j++) {
        const double *lo = s->hull_low + (size_t)j * B, *hi = s->hull_high + (size_t)j * B;
        const double xj = x[j], wj = s->immutable[j] ? 0.0 : s->w[j];
        const double outside = s->immutable[j] ? INFINITY : 0.0;
        for (int b = 0; b < B; b++) {
            double point = MIN(MAX(xj, lo[b]), hi[b]);
            bound[b] += point == xj ? 0.0 : outside + wj * fabs(point - xj);
        }
    }
    if (s->requirement == CHANGE) {   /* missed[b]: +inf until an interval meets the block's range */
        for (int b = 0; b < B; b++) missed[b] = INFINITY;
        for (int q = 0; q < 2 * n; q++) {
            const int i = q % n;
            const double *low = s->hull_out_low + (size_t)i * B, *high = s->hull_out_high + (size_t)i * B;
            const double lo = r[i] + e_lower[q], hi = r[i] + e_upper[q];
            if (!(e_lower[q] <= e_upper[q])) continue;
            for (int b = 0; b < B; b++) missed[b] = high[b] >= lo && low[b] <= hi ? 0.0 : missed[b];
        }
        for (int b = 0; b < B; b++) bound[b] += missed[b];
        return;
    }
    for (int i = 0; i < n; i++) {
        const double *low = s->hull_out_low + (size_t)i * B, *high = s->hull_out_high + (size_t)i * B;
        const double ri = r[i], weight = s->beta * s->v[i];
        if (s->requirement == BAND) {   /* +inf where the hull's output range misses the band */
            const double lo = ri + e_lower[i], hi = ri + e_upper[i];
            for (int b = 0; b < B; b++) bound[b] += low[b] > hi || high[b] < lo ? INFINITY : 0.0;
            continue;
        }
        for (int b = 0; b < B; b++) {
            double gap = MAX(MAX(low[b] - ri, ri - high[b]), 0.0);
            bound[b] += weight * gap * gap;
        }
    }
}

/* The weighted L1 distance from x to each box of block b (LEAF_BLOCK,) and each box's
   point nearest x, d0 (+inf where an immutable feature lies outside the box; closed
   leaves +inf). */
static void box_distances(const Search *s, const float *x, int b, v4d near[][HALVES], v4d *total) {
    const int m = s->m;
    const v4d *closed = (const v4d *)(s->closed + AT(b, 1, 0));
    for (int h = 0; h < HALVES; h++) total[h] = closed[h];
    const double *box_low = s->box_low + AT(b, m, 0), *box_high = s->box_high + AT(b, m, 0);
    for (int j = 0; j < m; j++) {
        const v4d *lo = (const v4d *)(box_low + (size_t)j * LEAF_BLOCK);
        const v4d *hi = (const v4d *)(box_high + (size_t)j * LEAF_BLOCK);
        const v4d xj = splat(x[j]), wj = splat(s->w[j]);
        if (s->immutable[j]) {
            for (int h = 0; h < HALVES; h++) {
                near[j][h] = xj;
                total[h] += select((lo[h] <= xj) & (xj <= hi[h]), splat(0.0), splat(INFINITY));
            }
            continue;
        }
        for (int h = 0; h < HALVES; h++) {
            v4d point = vmin(vmax(xj, lo[h]), hi[h]);
            near[j][h] = point;
            total[h] += wj * vabs(point - xj);
        }
    }
}

/* The bounds of block b's leaves (LEAF_BLOCK,): the distance to each box (from x to its
   nearest point d0), plus a bound on what moving past d0 must add. Target mode: the
   larger of the interval bound (each e_i^2's minimum over the box) and the axis bound
   (moving past d0 costs at least price_i per unit of |V_i^1/2 e_i| removed, price_i the
   cheapest mutable feature's w_j / |V_i^1/2 C_ij|, so J >= distance + min_t price_i t +
   beta (s_i - t)^2, s_i = |V_i^1/2 e_i(d0)|, a Huber function of s_i, for each output i).
   The band: +inf where an output's range over the box misses its band, else the largest
   over outputs of the band's shortfall at d0 times the cheapest mutable feature's
   w_j / |C_ij|. Minimal change: the least such term over the intervals the range meets
   (+inf where it meets none). */
static void leaf_bounds(const Search *s, const float *x, const float *r, const float *e_lower, const float *e_upper,
                        int b, double *bound, double *e_near) {
    const int m = s->m, n = s->n;
    v4d near[MAX_M][HALVES], total[HALVES], interval[HALVES], axis[HALVES], cheapest[HALVES];
    box_distances(s, x, b, near, total);
    for (int h = 0; h < HALVES; h++) {
        interval[h] = axis[h] = splat(0.0);
        cheapest[h] = splat(INFINITY);
    }
    const double q = s->beta;
    for (int i = 0; i < n; i++) {
        const size_t row = AT(b, n, 0) + (size_t)i * LEAF_BLOCK;
        const v4d *low = (const v4d *)(s->out_low + row), *high = (const v4d *)(s->out_high + row);
        const v4d *price = (const v4d *)(s->axis_price + row), *intercept = (const v4d *)(s->block_intercept + row);
        const double *c_i = s->block_coef + AT(b, n * m, 0) + (size_t)i * m * LEAF_BLOCK;
        const v4d ri = splat(r[i]), weight = splat(q * s->v[i]), root_v = splat(s->root_v[i]);
        v4d at_near[HALVES], fixed_part[HALVES];   /* e_i at d0; the immutable features' part of it */
        for (int h = 0; h < HALVES; h++) {
            at_near[h] = intercept[h] - ri;
            fixed_part[h] = splat(0.0);
        }
#pragma GCC unroll 8
        for (int j = 0; j < m; j++) {
            const v4d *c_ij = (const v4d *)(c_i + (size_t)j * LEAF_BLOCK);
            for (int h = 0; h < HALVES; h++) at_near[h] += c_ij[h] * near[j][h];
        }
        for (int a = 0; a < s->num_immutable; a++) {
            const int j = s->immutable_index[a];
            const v4d *c_ij = (const v4d *)(c_i + (size_t)j * LEAF_BLOCK);
            for (int h = 0; h < HALVES; h++) fixed_part[h] += c_ij[h] * near[j][h];
        }
        for (int h = 0; h < HALVES; h++) {
            const v4d e = at_near[h], fixed = fixed_part[h];
            if (e_near) memcpy(e_near + (size_t)i * s->B * LEAF_BLOCK + AT(b, 1, 4 * h), &e, sizeof(e));
            const v4d *unit_price = (const v4d *)(s->band_price + row);
            if (s->requirement == CHANGE) {
                for (int side = 0; side < 2; side++) {
                    const v4d lo = splat(e_lower[side * n + i]), hi = splat(e_upper[side * n + i]);
                    v4d misses = (v4d)((low[h] + fixed - ri > hi) | (high[h] + fixed - ri < lo) | (lo > hi));
                    v4d shortfall = vmax(vmax(lo - e, e - hi), splat(0.0));
                    v4d cost = select(shortfall > splat(0.0), shortfall * unit_price[h], splat(0.0));
                    cheapest[h] = vmin(cheapest[h], select((v4i)misses, splat(INFINITY), cost));
                }
                continue;
            }
            if (s->requirement == BAND) {
                const v4d lo = splat(e_lower[i]), hi = splat(e_upper[i]);
                v4d misses = (v4d)((low[h] + fixed - ri > hi) | (high[h] + fixed - ri < lo));
                v4d shortfall = vmax(vmax(lo - e, e - hi), splat(0.0));
                interval[h] += select((v4i)misses, splat(INFINITY), splat(0.0));
                axis[h] = vmax(axis[h], select(shortfall > splat(0.0), shortfall * unit_price[h], splat(0.0)));
                continue;
            }
            v4d gap = vmax(vmax(low[h] + fixed - ri, ri - high[h] - fixed), splat(0.0));
            interval[h] += weight * gap * gap;
            v4d size = root_v * vabs(e), p = price[h];
            v4d huber = select(splat(2 * q) * size <= p, splat(q) * size * size, p * size - p * p * splat(0.25 / q));
            axis[h] = vmax(axis[h], huber);
        }
    }
    for (int h = 0; h < HALVES; h++) {
        v4d out = total[h] + (s->requirement == CHANGE ? cheapest[h]
                              : s->requirement == BAND ? interval[h] + axis[h] : vmax(interval[h], axis[h]));
        memcpy(bound + 4 * h, &out, sizeof(out));
    }
}

/* One state: entries (blocks, then their leaves) tightened and leaves solved exactly,
   lowest bound first, until no bound is below the k-th best J. */
static void search_state(const Search *s, int state, Scratch *w) {
    const int m = s->m, n = s->n, L = s->L, k = s->k, B = s->B;
    const float *x = s->x + (size_t)state * m, *r = s->r + (size_t)state * n;
    const int intervals = s->requirement == CHANGE ? 2 * n : n;
    const float *e_lower = s->e_lower + (size_t)state * intervals, *e_upper = s->e_upper + (size_t)state * intervals;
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
    int32_t *counts = s->counts + (size_t)state * 4;
    counts[0] = counts[1] = counts[2] = counts[3] = 0;
    int feasible = 0, size = 0;
    double bound[LEAF_BLOCK];
    if (s->bounds_only == EVERY_LEAF) {   /* every leaf's bound, as a search would open every block */
        for (int b = 0; b < B; b++) {
            leaf_bounds(s, x, r, e_lower, e_upper, b, bound, NULL);
            for (int t = 0; t < LEAF_BLOCK; t++) feasible |= bound[t] < INFINITY;
        }
        counts[0] = L;
        s->any_feasible[state] = (uint8_t)feasible;
        return;
    }
    block_bounds(s, x, r, e_lower, e_upper, w->block_bound, w->block_missed);
    if (s->bounds_only == TWICE) block_bounds(s, x, r, e_lower, e_upper, w->block_bound, w->block_missed);
    for (int b = 0; b < B; b++)
        if (w->block_bound[b] < INFINITY) w->heap[size++] = (Entry){w->block_bound[b] * SLACK, L + b};
    for (int i = size / 2 - 1; i >= 0; i--) sift_down(w->heap, size, i);
    LeafProblem p;
    while (size > 0 && w->heap[0].bound < best_exact[k - 1]) {
        const Entry top = w->heap[0];
        if (top.leaf >= L) {   /* a block: its leaves' bounds, those below the k-th best J kept */
            const int b = top.leaf - L;
            heap_pop(w->heap, &size);
            leaf_bounds(s, x, r, e_lower, e_upper, b, bound, w->e_near);
            if (s->bounds_only == TWICE) leaf_bounds(s, x, r, e_lower, e_upper, b, bound, w->e_near);
            for (int t = 0; t < LEAF_BLOCK && b * LEAF_BLOCK + t < L; t++) {
                counts[0]++;
                feasible |= bound[t] < INFINITY;
                double kept = MAX(bound[t] * SLACK, top.bound);
                if (!(kept < best_exact[k - 1])) continue;
                w->tier[b * LEAF_BLOCK + t] = 0;
                heap_push(w->heap, &size, (Entry){kept, b * LEAF_BLOCK + t});
            }
            continue;
        }
        const int leaf = top.leaf;
        double *start = w->start + (size_t)leaf * m;
        double e_near[MAX_N];   /* e(d0), kept when the leaf's block was bounded */
        for (int i = 0; i < n; i++) e_near[i] = w->e_near[(size_t)i * B * LEAF_BLOCK + leaf];
        if (s->requirement == CHANGE && w->tier[leaf] == 0) {   /* minimal change: the leaf's optimum */
            leaf_box(s, leaf, x, &p);
            int ask = 0;
            const double optimum = change_optimum(s, &p, leaf, e_near, e_lower, e_upper, best_exact[k - 1] / SLACK,
                                                  &ask);
            counts[1]++;
            if (!(optimum * SLACK < best_exact[k - 1])) {
                heap_pop(w->heap, &size);
                continue;
            }
            w->tier[leaf]++;
            w->ask[leaf] = (uint8_t)ask;
            w->heap[0].bound = MAX(top.bound, optimum * SLACK);
            sift_down(w->heap, size, 0);
            continue;
        }
        if (s->requirement == NONE && w->tier[leaf] == 0) {   /* the one-output bound at d0 */
            leaf_box(s, leaf, x, &p);
            memcpy(start, p.d0, sizeof(double) * m);
            counts[1]++;
            w->tier[leaf]++;
            w->heap[0].bound = MAX(top.bound, bound_along(s, &p, e_near, e_near) * SLACK);   /* it stays, maybe lower */
            sift_down(w->heap, size, 0);
            continue;
        }
        if (s->requirement == BAND) leaf_box(s, leaf, x, &p);   /* (the band reads e(d0) alone) */
        else leaf_problem(s, leaf, x, r, &p);
        if (s->requirement == BAND && w->tier[leaf] == 0) {   /* the band: its relaxation, then the LP */
            counts[1]++;
            w->tier[leaf]++;
            const double enough = best_exact[k - 1] / SLACK;
            w->heap[0].bound = MAX(top.bound, band_relaxation(s, &p, e_near, e_lower, e_upper, enough) * SLACK);
            sift_down(w->heap, size, 0);
            continue;
        }
        /* One output: the nearest-point bound is the leaf's optimum, solved in closed form. */
        if (s->requirement == NONE && n > 1 && w->tier[leaf] == 1) {   /* the bound again after coordinate descent */
            double e_dir[MAX_N];
            coordinate_descent(s, &p, start, REFINE_SWEEPS);
            errors_at(s, &p, start, e_dir);
            counts[2]++;
            w->tier[leaf]++;
            w->heap[0].bound = MAX(top.bound, bound_along(s, &p, e_dir, e_near) * SLACK);
            sift_down(w->heap, size, 0);
            continue;
        }
        heap_pop(w->heap, &size);
        double d[MAX_M];
        const int ask = s->requirement == CHANGE ? w->ask[leaf] : 0, asked_output = ask % n;
        if (s->requirement == CHANGE) {
            double c[MAX_M];
            for (int j = 0; j < m; j++) c[j] = p.coef[asked_output * m + j];
            counts[3]++;
            knapsack_move(s, c, e_near[asked_output], e_lower[ask], e_upper[ask], &p, d);
        } else if (s->requirement == BAND) {
            counts[3]++;
            if (!band_lp(s, &p, e_near, e_lower, e_upper, d)) continue;   /* the box does not meet the band */
        } else if (n == 1) {
            counts[3]++;
            one_output_minimiser(s, &p, d);
        } else {
            counts[3]++;
            memcpy(d, start, sizeof(double) * m);
            solve_leaf(s, &p, d);
        }
        /* Round to float32 inside the box; with the paper's objective features that barely
           moved stay at x (with a requirement the point is kept as it is: it meets it). */
        float point[MAX_M];
        double moved[MAX_M];
        for (int j = 0; j < m; j++) {
            float v = s->requirement == NONE && fabs(d[j]) <= s->change_tol[j] ? x[j] : (float)(x[j] + d[j]);
            float low = (float)(x[j] + p.dl[j]), high = (float)(x[j] + p.du[j]);
            v = v < low ? low : v > high ? high : v;
            point[j] = v;
            moved[j] = (double)v - x[j];
        }
        if (s->requirement == CHANGE) {   /* the change still met at the rounded point (to 1e-5 output scales) */
            double e[MAX_N];
            errors_at(s, &p, moved, e);
            const double miss = MAX(MAX(e_lower[ask] - e[asked_output], e[asked_output] - e_upper[ask]), 0.0);
            if (!(miss * s->root_v[asked_output] <= 1e-5)) continue;
        }
        double value = s->requirement != NONE ? weighted_distance(s, moved) : leaf_objective(s, p.coef, p.e0, moved);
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
    s->any_feasible[state] = (uint8_t)(feasible || best_exact[0] < INFINITY);
}

/* States are dealt to the threads a few at a time as they finish (a state's result
   depends on nothing but its own inputs: which thread solves it does not matter). */
#define STATES_PER_DEAL 8

typedef struct {
    const Search *search;
    int *next;       /* the first state not yet dealt (shared, atomic) */
    int failed;
} Share;

static void *run_share(void *arg) {
    Share *share = (Share *)arg;
    const Search *s = share->search;
    Scratch w = {malloc(sizeof(Entry) * (size_t)(s->B + s->L)), malloc(s->L), malloc(sizeof(double) * (size_t)s->L * s->m),
                 malloc(sizeof(double) * s->B), malloc(sizeof(double) * s->B),
                 malloc(sizeof(double) * (size_t)s->n * s->B * LEAF_BLOCK), malloc(s->L)};
    if (!w.heap || !w.tier || !w.start || !w.block_bound || !w.block_missed || !w.e_near || !w.ask) {
        share->failed = 1;
    } else {
        for (;;) {
            int begin = __atomic_fetch_add(share->next, STATES_PER_DEAL, __ATOMIC_RELAXED);
            if (begin >= s->S) break;
            int end = MIN(begin + STATES_PER_DEAL, s->S);
            for (int state = begin; state < end; state++) search_state(s, state, &w);
        }
    }
    free(w.heap);
    free(w.tier);
    free(w.start);
    free(w.block_bound);
    free(w.block_missed);
    free(w.e_near);
    free(w.ask);
    return NULL;
}

/* Returns 0 on success, 1 for sizes out of range, 2 when memory or threads ran out. */
int lmtcfe_target_search(int S, int m, int n, int L, int k, int max_steps, int threads, int bounds_only, int requirement,
                         int lp_max_pivots, const float *x, const float *r, const float *e_lower, const float *e_upper,
                         const float *lower, const float *upper, const uint8_t *leaf_ok, const float *coef,
                         const float *intercept, const float *w, const float *v, const float *change_tol,
                         const uint8_t *immutable, float beta, float lp_tolerance, float lp_pivot_tolerance,
                         float *x_cf, int32_t *leaf_out, float *objective, uint8_t *any_feasible, int32_t *counts) {
    if (m < 1 || m > MAX_M || n < 1 || n > MAX_N || k < 1 || k > 64 || L < 1 || S < 0 || requirement < NONE ||
        requirement > CHANGE)
        return 1;
    Search s = {.S = S, .m = m, .n = n, .L = L, .k = k, .max_steps = max_steps, .x = x, .r = r, .lower = lower,
                .upper = upper, .leaf_ok = leaf_ok, .coef = coef, .intercept = intercept, .w = w, .v = v,
                .change_tol = change_tol, .immutable = immutable, .beta = beta, .requirement = requirement,
                .lp_max_pivots = lp_max_pivots, .e_lower = e_lower, .e_upper = e_upper, .lp_tolerance = lp_tolerance,
                .lp_pivot_tolerance = lp_pivot_tolerance, .x_cf = x_cf, .leaf_out = leaf_out, .objective = objective,
                .any_feasible = any_feasible, .counts = counts, .bounds_only = bounds_only};
    s.B = (L + LEAF_BLOCK - 1) / LEAF_BLOCK;
    const size_t slots = (size_t)s.B * LEAF_BLOCK;
    struct { double **table; size_t size; } tables[] = {
        {&s.hessian, (size_t)L * m * m}, {&s.inverse_curvature, (size_t)L * m}, {&s.descent_shrink, (size_t)L * m},
        {&s.box_low, slots * m}, {&s.box_high, slots * m}, {&s.block_coef, slots * n * m},
        {&s.block_intercept, slots * n}, {&s.out_low, slots * n}, {&s.out_high, slots * n},
        {&s.axis_price, slots * n}, {&s.band_price, slots * n}, {&s.closed, slots}, {&s.hull_low, (size_t)s.B * m},
        {&s.hull_high, (size_t)s.B * m}, {&s.hull_out_low, (size_t)s.B * n}, {&s.hull_out_high, (size_t)s.B * n},
        {&s.hull_closed, (size_t)s.B}};
    const int num_tables = sizeof(tables) / sizeof(tables[0]);
    int status = 0;
    for (int t = 0; t < num_tables; t++) {   /* 64-byte aligned (whole blocks of leaves are vectors), zeroed */
        size_t bytes = (tables[t].size * sizeof(double) + 63) / 64 * 64;
        if ((*tables[t].table = aligned_alloc(64, bytes ? bytes : 64))) memset(*tables[t].table, 0, bytes);
        else status = 2;
    }
    for (int i = 0; i < n; i++) s.root_v[i] = sqrt((double)v[i]);
    for (int j = 0; j < m; j++)
        if (immutable[j]) s.immutable_index[s.num_immutable++] = j;
    if (!status) {
        precompute_leaves(&s);
        if (threads < 1) threads = 1;
        if (threads > S) threads = S > 0 ? S : 1;
        if (threads > 256) threads = 256;
        Share shares[256];
        int next = 0;
        pthread_t ids[256];
        int joined[256] = {0};
        for (int t = 0; t < threads; t++)
            shares[t] = (Share){&s, &next, 0};
        for (int t = 1; t < threads; t++) {
            joined[t] = pthread_create(&ids[t], NULL, run_share, &shares[t]) == 0;
            if (!joined[t]) run_share(&shares[t]);   /* no thread: this one does it */
        }
        run_share(&shares[0]);
        for (int t = 1; t < threads; t++)
            if (joined[t]) pthread_join(ids[t], NULL);
        for (int t = 0; t < threads; t++)
            if (shares[t].failed) status = 2;
    }
    for (int t = 0; t < num_tables; t++) free(*tables[t].table);
    return status;
}

/* The XLA FFI handler. Arguments: x (S, m), r (S, n), e_lower, e_upper (S, n) (the band's
   error bounds), (S, 2n) (minimal change's intervals) or unread (NONE), lower, upper (L, m)
   float32, leaf_ok (L,) uint8, coef (L, n, m), intercept (L, n), w (m,), v (n,),
   change_tol (m,) float32, immutable (m,) uint8, float32 (3,) beta, the LP's tolerance and
   pivot tolerance, and int32 (6,) k, max_steps, threads, bounds_only (SEARCH, EVERY_LEAF,
   TWICE), the requirement (NONE, BAND, CHANGE), the LP's most pivots. Results: x_cf
   (S, k, m) float32, leaf (S, k) int32, J (S, k) float32, any_feasible (S,) uint8, counts
   (S, 4) int32. */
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
    if (frame->args.size != 15 || frame->rets.size != 5) {
        XLA_FFI_Error_Create_Args error = {sizeof(error), NULL, "lmtcfe_target_search: expected 15 arguments and 5 results",
                                           XLA_FFI_Error_Code_INVALID_ARGUMENT};
        return api->XLA_FFI_Error_Create(&error);
    }
    const float *real = buffer_data(in, 13);
    const int32_t *param = buffer_data(in, 14);
    const int64_t intervals = (param[4] == CHANGE ? 2 : 1) * buffer_dim(in, 1, 1);
    if (param[4] != NONE && (buffer_dim(in, 2, 1) != intervals || buffer_dim(in, 3, 1) != intervals)) {
        XLA_FFI_Error_Create_Args error = {sizeof(error), NULL,
                                           "lmtcfe_target_search: e_lower, e_upper: expected (S, n) with the band, "
                                           "(S, 2n) with minimal change",
                                           XLA_FFI_Error_Code_INVALID_ARGUMENT};
        return api->XLA_FFI_Error_Create(&error);
    }
    int status = lmtcfe_target_search(
        (int)buffer_dim(in, 0, 0), (int)buffer_dim(in, 0, 1), (int)buffer_dim(in, 1, 1), (int)buffer_dim(in, 7, 0),
        param[0], param[1], param[2], param[3], param[4], param[5], buffer_data(in, 0), buffer_data(in, 1),
        buffer_data(in, 2), buffer_data(in, 3), buffer_data(in, 4), buffer_data(in, 5), buffer_data(in, 6),
        buffer_data(in, 7), buffer_data(in, 8), buffer_data(in, 9), buffer_data(in, 10), buffer_data(in, 11),
        buffer_data(in, 12), real[0], real[1], real[2], buffer_data(out, 0), buffer_data(out, 1), buffer_data(out, 2),
        buffer_data(out, 3), buffer_data(out, 4));
    if (!status) return NULL;
    XLA_FFI_Error_Create_Args error = {
        sizeof(error), NULL,
        status == 1 ? "lmtcfe_target_search: sizes out of range (m, n <= 32, k <= 64)" : "lmtcfe_target_search: out of memory",
        status == 1 ? XLA_FFI_Error_Code_INVALID_ARGUMENT : XLA_FFI_Error_Code_RESOURCE_EXHAUSTED};
    return api->XLA_FFI_Error_Create(&error);
}

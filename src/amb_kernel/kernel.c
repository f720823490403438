/* Per-sample kernels of the numerical cores (amb_kernel/__init__.py loads this file).
 *
 * Each function takes one struct of pointers into numpy buffers that its core preallocated
 * and filled once per design (the matrices folded in Python, stored column-major here), so a
 * call from ctypes passes one address.  The numpy code of each core is the reference; these
 * functions do the same operations in the same order, except that a matrix-vector product
 * sums its terms in column order where BLAS blocks them (rounding: docs/performance.md,
 * fourth round).  Compiled with -ffp-contract=off: no fused multiply-add, so the order
 * written here is the order computed.
 */
#include <math.h>
#include <string.h>

/* y = M x, M (rows, cols) stored column-major (mt[j * rows + i] = M[i, j]);
 * y[i] = ((M[i,0] x[0] + M[i,1] x[1]) + ...) + M[i,cols-1] x[cols-1].
 * Compiled for AVX-512, AVX2 and plain x86-64, chosen at load time: the rows are independent
 * and no sum is reordered, so every version gives the same bits. */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("avx512f", "avx2", "default")))
#endif
static void matvec(const double *restrict mt, const double *restrict x, double *restrict y,
                   long rows, long cols)
{
    for (long i = 0; i < rows; i++)
        y[i] = 0.0;
    long j = 0;
    for (; j + 4 <= cols; j += 4) {
        const double *c0 = mt + j * rows, *c1 = c0 + rows, *c2 = c1 + rows, *c3 = c2 + rows;
        const double x0 = x[j], x1 = x[j + 1], x2 = x[j + 2], x3 = x[j + 3];
        for (long i = 0; i < rows; i++)
            y[i] = (((y[i] + c0[i] * x0) + c1[i] * x1) + c2[i] * x2) + c3[i] * x3;
    }
    for (; j < cols; j++) {
        const double *c0 = mt + j * rows;
        const double x0 = x[j];
        for (long i = 0; i < rows; i++)
            y[i] += c0[i] * x0;
    }
}

/* ---- KalmanObserver.estimate (amb_controller/observer.py), the folded form ----------------
 * h1 = M1 X; the known force's gaps h1[:n_g] clipped to [gap_min, gap_max], g^-2 into
 * X[i_g:] ((8) at zero current); h2 = M2 X; the next prediction h2[:n] into X[:n]; with an
 * output force (n_o > 0, `GapForceMap`): the output map's gaps h2[i_o:i_o + n_o] clipped to
 * [out_min, out_max], g^-2 into r_ext[:n_o] (r_ext[n_o] = 1), extra = F r_ext. */
typedef struct {
    const double *m1t, *m2t;
    double *x, *h1, *h2;
    const double *gap_min, *gap_max;
    const double *ft;
    double *r_ext;
    const double *out_min, *out_max;
    double *extra;
    long size, rows1, rows2, n_g, i_g, n, n_o, i_o, rows_f;
} amb_observer;

static void clip_power(double *restrict g, const double *restrict lo, const double *restrict hi,
                       double *restrict r, long n)
{
    for (long j = 0; j < n; j++) {
        double v = g[j];
        if (v < lo[j])                 /* np.maximum, then np.minimum: NaN stays NaN */
            v = lo[j];
        if (v > hi[j])
            v = hi[j];
        g[j] = v;
        r[j] = pow(v, -2.0);
    }
}

void amb_observer_estimate(const amb_observer *s)
{
    double *x = s->x, *h1 = s->h1;
    matvec(s->m1t, x, h1, s->rows1, s->size);
    clip_power(h1, s->gap_min, s->gap_max, x + s->i_g, s->n_g);
    matvec(s->m2t, x, s->h2, s->rows2, s->size);
    memcpy(x, s->h2, (size_t)s->n * sizeof(double));
    if (s->n_o > 0) {
        clip_power(s->h2 + s->i_o, s->out_min, s->out_max, s->r_ext, s->n_o);
        matvec(s->ft, s->r_ext, s->extra, s->rows_f, s->n_o + 1);
    }
}

/* ---- ActuatorAllocator.currents (amb_actuators/core.py), the nonlinear law ----------------
 * h = M u: [F_A (3), 2 F_A, gaps]; gaps clipped to [gap_lo, gap_hi], to g^-2; ab = AB g^-2:
 * [4 alpha, beta]; disc = beta^2 + 4 alpha F_A.  Returns 1 when every pair reaches its force
 * (disc >= 0): then current = 2 F_A / (beta + sqrt(disc)) (the inverse of (8)), out[n:2n] the
 * current clipped to +-limit and saturated = (clipped != current).  Returns 0 otherwise, with
 * h, ab and disc written for the core's branch of the unreachable pairs. */
typedef struct {
    const double *mt, *abt;
    const double *u;
    double *h, *ab, *disc, *out;
    unsigned char *saturated;
    const double *gap_lo, *gap_hi, *limit;
    long n, cols;
} amb_allocator;

int amb_allocator_currents(const amb_allocator *s)
{
    const long n = s->n;
    double *h = s->h, *ab = s->ab, *disc = s->disc, *out = s->out;
    matvec(s->mt, s->u, h, 4 * n, s->cols);
    double *gaps = h + 2 * n;
    for (long j = 0; j < 2 * n; j++) {
        double g = gaps[j];
        if (g < s->gap_lo[j])
            g = s->gap_lo[j];
        if (g > s->gap_hi[j])
            g = s->gap_hi[j];
        gaps[j] = pow(g, -2.0);
    }
    matvec(s->abt, gaps, ab, 2 * n, 2 * n);
    int reachable = 1;
    for (long j = 0; j < n; j++) {
        const double b = ab[n + j];
        disc[j] = b * b + ab[j] * h[j];
        if (!(disc[j] >= 0.0))
            reachable = 0;
    }
    if (!reachable)
        return 0;
    for (long j = 0; j < n; j++) {
        const double current = h[n + j] / (ab[n + j] + sqrt(disc[j]));
        double clipped = current;
        if (clipped < -s->limit[j])
            clipped = -s->limit[j];
        if (clipped > s->limit[j])
            clipped = s->limit[j];
        out[j] = h[j];
        out[n + j] = clipped;
        s->saturated[j] = clipped != current;
    }
    return 1;
}

/* ---- Plant._step_free (amb_plant_sim/plant.py), the nonlinear force law -------------------
 * On U = [z (nz), r2 (20), f (5), z* (nz), r2* (20)], z = [x (n), 1, i_applied]:
 * v = K z ([H0 + i, H0 - i, k1 - d, k2 + d] of (8)); no gap at its bearing, else return 0;
 * r2 = (v[:20] / v[20:])^2; x* = P U[:nz + 25]; z*'s inputs = z's; the same on z*;
 * x' = Q U into z[:n].  Returns 1 (stepped) or 0 (a contact: nothing of z changed). */
typedef struct {
    const double *kt, *pt, *qt;
    double *u, *v, *x_next;
    const double *gap_limit;
    long n, nz, size;
} amb_plant_free;

static int ratios(const amb_plant_free *s, double *r2)
{
    const double *v = s->v;
    for (long j = 0; j < 20; j++)
        if (v[20 + j] <= s->gap_limit[j])
            return 0;
    for (long j = 0; j < 20; j++) {
        const double r = v[j] / v[20 + j];
        r2[j] = r * r;
    }
    return 1;
}

int amb_plant_free_step(const amb_plant_free *s)
{
    const long n = s->n, nz = s->nz;
    double *u = s->u;
    double *zs = u + nz + 25;
    matvec(s->kt, u, s->v, 40, nz);
    if (!ratios(s, u + nz))
        return 0;
    matvec(s->pt, u, zs, n, nz + 25);                 /* predictor x* */
    memcpy(zs + n + 1, u + n + 1, (size_t)(nz - n - 1) * sizeof(double));
    matvec(s->kt, zs, s->v, 40, nz);
    if (!ratios(s, zs + nz))
        return 0;
    matvec(s->qt, u, s->x_next, n, s->size);         /* corrector */
    memcpy(u, s->x_next, (size_t)n * sizeof(double));
    return 1;
}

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

/* ---- Plant._try (amb_plant_sim/plant.py), the nonlinear force law ------------------------
 * One block of length tau with a fixed contact set from z (nz) and the held force f (5):
 * pen0, rate0 = gap_limit - K_gap z, -K_rate x; the predictor-corrector of Plant._advance
 * with this block's matrices (v = K z, r2 = (v[:20] / v[20:])^2, x* = Pz z + Pr r2 + Pf f,
 * the same on z* = [x*, z[n:]], x' = x* + Qr (r2* - r2) - Qx (x* - x)) into x_new; pen1,
 * rate1 at [x', z[n:]]; on the cubic Hermite grid (hg, hrg: 8 x 4, row-major, of the ends
 * [pen0, tau rate0, pen1, tau rate1]) the penetration and the contact force
 * kc pen + (cc / tau) rate into pen, force (8 x 20).  Returns 1 if the contact rule changes a
 * row's state somewhere on the grid (Python then locates the change), else 0. */
typedef struct {
    const double *kt, *kgt, *krt, *pzt, *prt, *pft, *qrt, *qxt;
    const double *gap_limit, *hg, *hrg;
    const double *z, *f;
    const unsigned char *active;
    double *x_new, *pen0, *rate0, *pen, *force, *work;
    double kc, cc, tau;
    long n, nz;
} amb_plant_try;

int amb_plant_try_block(const amb_plant_try *s)
{
    const long n = s->n, nz = s->nz;
    const double *z = s->z;
    double *v = s->work, *r2 = v + 40, *r2s = r2 + 20, *zs = r2s + 20, *t = zs + nz;
    double *ends = t + nz;                                 /* (4, 20) */
    matvec(s->kgt, z, s->pen0, 20, nz);
    for (long j = 0; j < 20; j++)
        s->pen0[j] = s->gap_limit[j] - s->pen0[j];
    matvec(s->krt, z, s->rate0, 20, n);
    for (long j = 0; j < 20; j++)
        s->rate0[j] = -s->rate0[j];
    matvec(s->kt, z, v, 40, nz);
    for (long j = 0; j < 20; j++) {
        const double r = v[j] / v[20 + j];
        r2[j] = r * r;
    }
    matvec(s->pzt, z, zs, n, nz);                          /* predictor x* */
    matvec(s->prt, r2, t, n, 20);
    for (long i = 0; i < n; i++)
        zs[i] += t[i];
    matvec(s->pft, s->f, t, n, 5);
    for (long i = 0; i < n; i++)
        zs[i] += t[i];
    memcpy(zs + n, z + n, (size_t)(nz - n) * sizeof(double));
    matvec(s->kt, zs, v, 40, nz);
    for (long j = 0; j < 20; j++) {
        const double r = v[j] / v[20 + j];
        r2s[j] = r * r - r2[j];
    }
    matvec(s->qrt, r2s, t, n, 20);                         /* corrector */
    for (long i = 0; i < n; i++)
        s->x_new[i] = zs[i] + t[i];
    double *dx = t;                                        /* t is free again: x* - x */
    for (long i = 0; i < n; i++)
        dx[i] = zs[i] - z[i];
    matvec(s->qxt, dx, v, n, n);
    for (long i = 0; i < n; i++)
        s->x_new[i] -= v[i];
    memcpy(zs, s->x_new, (size_t)n * sizeof(double));      /* the end state [x', z[n:]] */
    double *pen1 = ends + 40, *rate1 = ends + 60;
    matvec(s->kgt, zs, pen1, 20, nz);
    matvec(s->krt, zs, rate1, 20, n);
    for (long j = 0; j < 20; j++) {
        ends[j] = s->pen0[j];
        ends[20 + j] = s->tau * s->rate0[j];
        pen1[j] = s->gap_limit[j] - pen1[j];
        rate1[j] = s->tau * -rate1[j];
    }
    int changed = 0;
    const double damping = s->cc / s->tau;
    for (long g = 0; g < 8; g++) {
        const double *hg = s->hg + 4 * g, *hrg = s->hrg + 4 * g;
        for (long j = 0; j < 20; j++) {
            double p = 0.0, q = 0.0;
            for (long c = 0; c < 4; c++) {
                p += hg[c] * ends[20 * c + j];
                q += (s->kc * hg[c] + damping * hrg[c]) * ends[20 * c + j];
            }
            s->pen[20 * g + j] = p;
            s->force[20 * g + j] = q;
            const int on = s->active[j] != 0;
            const int now = (q >= 0.0) && (on || p >= 0.0);
            changed |= now != on;
        }
    }
    return changed;
}

/* ---- Controller.update (amb_controller/core.py) after a folded observer step --------------
 * inputs = [q_meas, q_ref, limit, v_ref, f_ref] (5 each).  y = q_meas; the observer's step
 * (amb_observer_estimate: q_hat, v_hat, f_s(q_hat), d_hat in its buffers); the reference
 * limited and prefiltered (21) into qf, e = qf - q_hat; the law's force (law 0: cascade with
 * a diagonal velocity gain (18)-(20), 1: the same with the full mass matrix (32), 2: sliding
 * mode with the boundary layer, 3: the sign law (24)-(30)); f_ref - d_hat for the sliding
 * mode's disturbance feed-forward (ff); + dK_b (q_meas - q_hat) (bias); the output limit,
 * the integrator with its anti-windup hold, the command into the observer's history (commit)
 * and the handover's 35 running means.  lag (law 1 only): the decoupled law's lag matching
 * (laws.CascadeLaw): + lrt (w - w_prev) + lvt v_hat with w = (v* - v_hat) / tsig, w_prev in
 * wp[0..4] (wp[5] != 0: held, else w itself).  c = [alpha, force limit, P_q, I_q, velocity limit,
 * velocity gain, m, k_e, k_z, u_max, m d, phi] (5 each); z_used: the z this sample's law
 * used (`Controller.last`).  Returns 1 if any output saturated.
 * Every expression in the order of core.py and laws.py. */
typedef struct {
    const amb_observer *obs;
    double *y, *cmd;
    const double *inputs, *c, *vgt, *dkbt;
    const double *q_hat, *v_hat, *f_s, *d_hat;
    double *qf, *z, *z_used, *means, *out, *e, *s;
    unsigned char *saturated;
    double t_s, mean_keep, mean_new;
    long n_u, law, ff, bias;
    const double *lrt, *lvt, *tsig;
    double *wp;
    long lag;
} amb_controller;

int amb_controller_update(const amb_controller *s)
{
    const double *in = s->inputs, *c = s->c;
    const double *q_meas = in, *q_ref = in + 5, *limit = in + 10, *v_ref = in + 15,
                 *f_ref = in + 20;
    const double *alpha = c, *f_lim = c + 5, *p = c + 10, *ig = c + 15, *v_lim = c + 20,
                 *vg = c + 25, *m = c + 30, *k_e = c + 35, *k_z = c + 40, *u_max = c + 45,
                 *m_d = c + 50, *layer = c + 55;
    memcpy(s->y, q_meas, 5 * sizeof(double));
    amb_observer_estimate(s->obs);
    const double *q_hat = s->q_hat, *v_hat = s->v_hat, *f_s = s->f_s, *d_hat = s->d_hat;
    double *qf = s->qf, *z = s->z, *e = s->e, *out = s->out;
    double f_law[5], force[5], hold[5], dv[5], fv[5], b[5];
    for (int j = 0; j < 5; j++) {
        const double r = q_ref[j], lim = limit[j];
        double f = qf[j];
        f += alpha[j] * ((r > lim ? lim : (r < -lim ? -lim : r)) - f);
        qf[j] = f;
        e[j] = f - q_hat[j];
        f_law[j] = s->ff ? f_ref[j] - d_hat[j] : f_ref[j];
    }
    if (s->law <= 1) {                                   /* cascade (18)-(20), (32) */
        for (int j = 0; j < 5; j++) {
            double v = p[j] * e[j] + ig[j] * z[j] + v_ref[j];
            if (v > v_lim[j]) {
                v = v_lim[j];
                hold[j] = 1.0;
            } else if (v < -v_lim[j]) {
                v = -v_lim[j];
                hold[j] = -1.0;
            } else {
                hold[j] = isnan(v) ? v : 0.0;
            }
            dv[j] = v - v_hat[j];
        }
        if (s->law == 0)
            for (int j = 0; j < 5; j++)
                fv[j] = vg[j] * dv[j];
        else
            matvec(s->vgt, dv, fv, 5, 5);
        if (s->lag) {                                    /* lag matching (laws.CascadeLaw) */
            double w[5], dw[5], fa[5], fb[5];
            double *wp = s->wp;
            for (int j = 0; j < 5; j++) {
                w[j] = dv[j] / s->tsig[j];
                dw[j] = w[j] - (wp[5] != 0.0 ? wp[j] : w[j]);
            }
            matvec(s->lrt, dw, fa, 5, 5);
            matvec(s->lvt, v_hat, fb, 5, 5);
            for (int j = 0; j < 5; j++) {
                fv[j] = fv[j] + (fa[j] + fb[j]);
                wp[j] = w[j];
            }
            wp[5] = 1.0;
        }
        for (int j = 0; j < 5; j++)
            force[j] = fv[j] - f_s[j] + f_law[j];
    } else {                                             /* sliding mode (24)-(30) */
        for (int j = 0; j < 5; j++) {
            const double de = v_ref[j] - v_hat[j];
            const double sv = de + k_e[j] * e[j] + k_z[j] * z[j];
            const double f_eq = m[j] * (k_e[j] * de + k_z[j] * e[j]) - f_s[j];
            double sw;
            if (s->law == 3) {
                sw = sv > 0.0 ? 1.0 : (sv < 0.0 ? -1.0 : sv * 0.0);
                hold[j] = 0.0;
            } else {
                sw = sv / layer[j];
                sw = sw > 1.0 ? 1.0 : (sw < -1.0 ? -1.0 : sw);
                hold[j] = sv > layer[j] ? 1.0 : (sv < -layer[j] ? -1.0 : (isnan(sv) ? sv : 0.0));
            }
            force[j] = f_eq + u_max[j] * sw + m_d[j] * sv + f_law[j];
            s->s[j] = sv;
        }
    }
    if (s->bias) {                      /* the bias-current stiffness at q_hat, not q_meas */
        for (int j = 0; j < 5; j++)
            dv[j] = q_meas[j] - q_hat[j];
        matvec(s->dkbt, dv, b, 5, 5);
        for (int j = 0; j < 5; j++)
            force[j] = force[j] + b[j];
    }
    memcpy(s->z_used, z, 5 * sizeof(double));
    int any = 0;
    for (int j = 0; j < 5; j++) {      /* output limit; anti-windup */
        const double f = force[j], lim = f_lim[j];
        double h = hold[j], o;
        if (f > lim) {
            o = lim;
            h += 1.0;
        } else if (f < -lim) {
            o = -lim;
            h -= 1.0;
        } else {
            o = f;
            if (isnan(f))
                h = f;
        }
        out[j] = o;
        z[j] = z[j] + s->t_s * e[j] * (h * e[j] <= 0.0 ? 1.0 : 0.0);
        s->saturated[j] = f != o;
        any |= f != o;
    }
    if (s->n_u > 1)                     /* KalmanObserver.commit */
        memmove(s->cmd, s->cmd + 5, (size_t)(s->n_u - 1) * 5 * sizeof(double));
    memcpy(s->cmd + (s->n_u - 1) * 5, out, 5 * sizeof(double));
    const double *parts[7] = {e, q_hat, v_hat, v_ref, f_ref, out, d_hat};
    double *means = s->means;
    for (int k = 0; k < 7; k++)
        for (int j = 0; j < 5; j++)
            means[5 * k + j] = s->mean_keep * means[5 * k + j] + s->mean_new * parts[k][j];
    return any;
}

/* ---- SensorTransform.update (amb_sensors/core.py) with SensorFaultDetector.check ----------
 * (amb_sensors/fault.py) on a sample where nothing is found: the parity r = w . x, the
 * dropout, stuck, burst and drift detectors' memories, q = J_SB x (2) and the filtered
 * backward difference dq.  Returns 0 when that is the whole sample (state and q, dq written);
 * 1 when the sample is not finite, a detector fires or the health changes: then nothing is
 * written and the Python lines run this sample (messages, the reduced J_SB, the health).
 * Counts are held as doubles (exact below 2^53). */
typedef struct {
    const double *x, *jt, *w, *range, *healthy, *redundant;
    double *prev, *same, *energy, *q_prev, *dq, *q;
    double residual, mean, above, since_residual;
    double stuck_residual, threshold, drift_threshold, a_drift, a_burst, burst_ratio,
           stuck_samples, persist_samples, alpha, dt;
    long detect, parity, inconsistent, have_prev, have_q_prev, filtered;
} amb_sensors;

/* SensorFaultDetector._burst_sensor: the redundant healthy sensor whose increment energy is
 * burst_ratio times every other's (ties as Python's sort of (energy, index), descending). */
static int burst_sensor(const amb_sensors *s, const double *energy)
{
    int i1 = -1, i2 = -1;
    for (int i = 0; i < 6; i++) {
        if (!(s->healthy[i] != 0.0 && s->redundant[i] != 0.0))
            continue;
        if (i1 < 0 || energy[i] >= energy[i1]) {
            i2 = i1;
            i1 = i;
        } else if (i2 < 0 || energy[i] >= energy[i2]) {
            i2 = i;
        }
    }
    if (i2 < 0)
        return -1;
    return energy[i1] > s->burst_ratio * energy[i2] ? i1 : -1;
}

int amb_sensors_update(amb_sensors *s)
{
    const double *x = s->x;
    for (int i = 0; i < 6; i++)
        if (!isfinite(x[i]))
            return 1;
    double same[6], energy[6];
    double r = 0.0, mean = s->mean, above = s->above, since = s->since_residual;
    if (s->detect) {
        if (s->parity)
            for (int i = 0; i < 6; i++)
                r += s->w[i] * x[i];
        for (int i = 0; i < 6; i++)           /* dropout */
            if (s->healthy[i] != 0.0 && (x[i] > s->range[i] || x[i] < -s->range[i]))
                return 1;
        since = fabs(r) > s->stuck_residual ? 0.0 : since + 1.0;
        memcpy(same, s->same, sizeof same);
        memcpy(energy, s->energy, sizeof energy);
        if (s->have_prev) {                    /* stuck; increment energies */
            const double b = s->a_burst;
            int changing = 0;
            for (int i = 0; i < 6; i++) {
                const double d = x[i] - s->prev[i];
                energy[i] = b * energy[i] + (1.0 - b) * d * d;
                if (d == 0.0) {
                    same[i] += 1.0;
                } else {
                    same[i] = 0.0;
                    changing += s->healthy[i] != 0.0;
                }
            }
            const int confirmed = s->parity ? since < s->stuck_samples : changing >= 3;
            if (confirmed)
                for (int i = 0; i < 6; i++)
                    if (s->healthy[i] != 0.0 && same[i] >= s->stuck_samples)
                        return 1;
        }
        if (s->parity) {                       /* burst, drift */
            above = fabs(r) > s->threshold ? above + 1.0 : 0.0;
            const double a = s->a_drift;
            mean = a * mean + (1.0 - a) * r;
            if (above >= s->persist_samples) {
                if (burst_sensor(s, energy) >= 0 || !s->inconsistent)
                    return 1;
            } else if (fabs(mean) > s->drift_threshold && !s->inconsistent) {
                return 1;
            }
        }
    }
    double *q = s->q, *q_prev = s->q_prev, *dq = s->dq;
    matvec(s->jt, x, q, 5, 6);                                       /* (2) */
    if (s->have_q_prev) {
        if (s->filtered) {
            const double alpha = s->alpha, gain = 1.0 - alpha;
            for (int j = 0; j < 5; j++)
                dq[j] = dq[j] * alpha + ((q[j] - q_prev[j]) / s->dt) * gain;
        } else {
            for (int j = 0; j < 5; j++)
                dq[j] = (q[j] - q_prev[j]) / s->dt;
        }
    } else {
        for (int j = 0; j < 5; j++)
            dq[j] = 0.0;
        s->have_q_prev = 1;
    }
    memcpy(q_prev, q, 5 * sizeof(double));
    if (s->detect) {
        memcpy(s->same, same, sizeof same);
        memcpy(s->energy, energy, sizeof energy);
        memcpy(s->prev, x, 6 * sizeof(double));
        s->have_prev = 1;
        s->residual = r;
        s->mean = mean;
        s->above = above;
        s->since_residual = since;
    }
    return 0;
}

/* ---- VibrationMonitor.push (amb_controller/vibration.py) -----------------------------------
 * One sample x (n): the Kahan sums of x and x^2 over the window (plus this sample, minus the
 * one leaving the ring of w samples), and per DOF the deque of (index, |x|) with decreasing
 * |x| (a ring of w + 1 entries from head[j], len[j] long): the window maximum at its head.
 * Returns 1 (nothing changed) if a value is not finite, else 0. */
typedef struct {
    const double *x;
    double *ring, *sums, *peak_index, *peak_value, *head, *len;
    double count;
    long n, w;
} amb_vibration;

int amb_vibration_push(amb_vibration *s)
{
    const long n = s->n, w = s->w, cap = w + 1;
    const double *x = s->x;
    for (long j = 0; j < n; j++)
        if (!isfinite(x[j]))
            return 1;
    const double k = s->count;
    const long slot = (long)fmod(k, (double)w);
    const double *leaving = k >= (double)w ? s->ring + slot * n : NULL;
    const double oldest = k - (double)w + 1.0;
    double *total = s->sums, *comp = s->sums + n, *total_sq = s->sums + 2 * n,
           *comp_sq = s->sums + 3 * n;
    for (long j = 0; j < n; j++) {
        const double value = x[j];
        double add, add_sq;
        if (leaving == NULL) {
            add = value;
            add_sq = value * value;
        } else {
            const double old = leaving[j];
            add = value - old;
            add_sq = value * value - old * old;
        }
        double y = add - comp[j];
        double t = total[j] + y;
        comp[j] = (t - total[j]) - y;
        total[j] = t;
        y = add_sq - comp_sq[j];
        t = total_sq[j] + y;
        comp_sq[j] = (t - total_sq[j]) - y;
        total_sq[j] = t;
        const double magnitude = fabs(value);
        double *index = s->peak_index + j * cap, *peak = s->peak_value + j * cap;
        long head = (long)s->head[j], len = (long)s->len[j];
        while (len > 0 && peak[(head + len - 1) % cap] <= magnitude)
            len--;
        index[(head + len) % cap] = k;
        peak[(head + len) % cap] = magnitude;
        len++;
        if (index[head] < oldest) {
            head = (head + 1) % cap;
            len--;
        }
        s->head[j] = (double)head;
        s->len[j] = (double)len;
    }
    memcpy(s->ring + slot * n, x, (size_t)n * sizeof(double));
    s->count = k + 1.0;
    return 0;
}

/* ---- CoilMonitor (amb_actuators/coil_fault.py): one period of the current-loop model and
 * the residual of the currents measured at its end ------------------------------------------
 * xu = [x (m); u (10)]: x = [Phi Gamma] xu (m > 0), y = x[:10] (else y = u) into history row
 * `head`; the residuals i_meas - history[row] for the rows of the delays allowed at this head
 * (rows[head], n_delays of them; exact: the head's row alone), their magnitudes and, per
 * pair, the smallest (best).  Returns 1 if a pair's best is above its threshold, else 0. */
typedef struct {
    const double *step;
    double *xu, *x_next, *history;
    const double *rows, *i_meas, *threshold;
    double *residuals, *magnitude, *best;
    long m, n_delays, head, exact;
} amb_coil;

int amb_coil_residual(const amb_coil *s)
{
    const long m = s->m, head = s->head;
    double *xu = s->xu;
    if (m > 0) {
        matvec(s->step, xu, s->x_next, m, m + 10);              /* x' = Phi x + Gamma u */
        memcpy(xu, s->x_next, (size_t)m * sizeof(double));
    }
    memcpy(s->history + head * 10, xu, 10 * sizeof(double));
    const long n_d = s->exact ? 1 : s->n_delays;
    int over = 0;
    for (long j = 0; j < 10; j++) {
        double best = 0.0;
        for (long d = 0; d < n_d; d++) {
            const long row = s->exact ? head : (long)s->rows[head * s->n_delays + d];
            const double r = s->i_meas[j] - s->history[row * 10 + j];
            const double a = fabs(r);
            s->residuals[d * 10 + j] = r;
            s->magnitude[d * 10 + j] = a;
            if (d == 0 || a < best)
                best = a;
        }
        s->best[j] = best;
        over |= best > s->threshold[j];
    }
    return over;
}

/* ---- ControllerSide._coil_saturated (amb_controller/composition.py) -----------------------
 * f_pair = J_BAF u (3); if no pair force is beyond +-near, -1 (the usual case); else the gaps
 * d = clip(d_op + A q, d_lo, d_hi), the range of force increments that |i| <= limit makes at
 * them ((8): alpha i^2 + beta i at i = -+limit, force_law.force_increment_range), and the DOF
 * whose coils (pattern, pair -> DOF) cannot make their pair force: bit j of the result. */
typedef struct {
    const double *jt, *near, *d_op, *at, *d_lo, *d_hi, *limit, *a, *h0, *k1, *k2, *pattern;
    const double *u, *q;
    double *f_pair, *d;
    double min_gap;
    long n;
} amb_coil_limit;

int amb_coil_saturated(const amb_coil_limit *s)
{
    const long n = s->n;
    matvec(s->jt, s->u, s->f_pair, n, 5);
    long p = 0;
    while (p < n && !(s->f_pair[p] > s->near[p] || s->f_pair[p] < -s->near[p]))
        p++;
    if (p == n)
        return -1;
    matvec(s->at, s->q, s->d, n, 5);
    int over = 0;
    for (p = 0; p < n; p++) {
        double d = s->d_op[p] + s->d[p];
        if (d < s->d_lo[p])            /* np.clip: np.maximum, then np.minimum */
            d = s->d_lo[p];
        if (d > s->d_hi[p])
            d = s->d_hi[p];
        double g_up = s->k1[p] - d, g_lo = s->k2[p] + d;
        if (g_up < s->min_gap)
            g_up = s->min_gap;
        if (g_lo < s->min_gap)
            g_lo = s->min_gap;
        const double inv_up = 1.0 / (g_up * g_up), inv_lo = 1.0 / (g_lo * g_lo);
        const double alpha = s->a[p] * (inv_up - inv_lo);
        const double beta = 2.0 * s->a[p] * s->h0[p] * (inv_up + inv_lo);
        const double lim = s->limit[p], square = alpha * lim * lim;
        const double e1 = square - beta * lim, e2 = square + beta * lim;
        const double lo = e1 < e2 ? e1 : e2, hi = e1 < e2 ? e2 : e1;
        if (s->f_pair[p] < lo || s->f_pair[p] > hi)
            for (long j = 0; j < 5; j++)
                if (s->pattern[p * 5 + j] != 0.0)
                    over |= 1 << j;
    }
    return over;
}

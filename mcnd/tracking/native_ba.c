/* The dense BA's per-point work in C (dba.py): projection, residual, Huber weight and the
 * per-edge 6x6 / 6 sums of the flow, photometric and depth terms in one pass a point.
 *
 * The torch implementation runs ~40 tensor ops over (E, M) arrays for each of these per
 * Gauss-Newton step; the BA's arrays are small (2-16 edges x 1200 points), so its cost was
 * the ops' overhead. Same formulas, in the same order as dba.py where it matters (float32
 * bilinear samples, the clamps, the validity tests); the sums differ by float rounding.
 * Plain C99, no Python or torch headers (built by mcnd.field.native.build).
 *
 * Layout: row-major, contiguous. Gji: (E, 4, 4) G_j G_i^-1; cam: fx, fy, cx, cy. Outputs
 * H: (E, 6, 6) sum w J^T J of d prediction / d xi_j, g: (E, 6) sum w J^T r, cost: (E,)
 * sum w r^2 (r = target - prediction). */
#include <math.h>
#include <stdint.h>

typedef struct {
    double u, v, X, Y, Z, x, y, iz, Rr[3];
    int valid;
    double J0[6], J1[6];
} Proj;

static inline void project(const double *G, double zi, const double *ray, const double *cam,
                           Proj *p) {
    const double fx = cam[0], fy = cam[1], cx = cam[2], cy = cam[3];
    for (int k = 0; k < 3; k++)
        p->Rr[k] = ray[0] * G[4 * k] + ray[1] * G[4 * k + 1] + ray[2] * G[4 * k + 2];
    p->X = p->Rr[0] / zi + G[3];
    p->Y = p->Rr[1] / zi + G[7];
    p->Z = p->Rr[2] / zi + G[11];
    p->valid = (p->Z > 0.05) && (zi > 0);
    double iz = 1.0 / (p->valid ? p->Z : 1.0);
    double x = p->X * iz, y = p->Y * iz;
    p->x = x, p->y = y, p->iz = iz;
    p->u = fx * x + cx;
    p->v = fy * y + cy;
    double fxx = -fx * x, fyx = fy * x;
    p->J0[0] = iz * fx, p->J0[1] = 0.0, p->J0[2] = fxx * iz, p->J0[3] = fxx * y;
    p->J0[4] = (1 + x * x) * fx, p->J0[5] = y * -fx;
    p->J1[0] = 0.0, p->J1[1] = iz * fy, p->J1[2] = (-fy * y) * iz;
    p->J1[3] = (1 + y * y) * -fy, p->J1[4] = fyx * y, p->J1[5] = fyx;
}

static inline double huber(double a, double weight, int ok, double delta) {
    if (!ok) return 0.0;
    double hub = a <= delta ? 1.0 : delta / (a > 1e-12 ? a : 1e-12);
    return weight * hub;
}

/* upper triangle of w J J^T into H (6x6), w J r into g */
static inline void add_outer(double *H, double *g, const double *J, double w, double r) {
    for (int a = 0; a < 6; a++) {
        double wa = w * J[a];
        for (int b = a; b < 6; b++) H[6 * a + b] += wa * J[b];
        g[a] += wa * r;
    }
}

/* An edge's sums start at 0: its 6x6 block and 6-vector. */
static inline void zero_edge(double *He, double *ge) {
    for (int k = 0; k < 36; k++) He[k] = 0.0;
    for (int k = 0; k < 6; k++) ge[k] = 0.0;
}

static inline void mirror(double *H) {
    for (int a = 0; a < 6; a++)
        for (int b = 0; b < a; b++) H[6 * a + b] = H[6 * b + a];
}

/* Flow edges: zi (E, M) inverse depth of each edge's source points; rays (M, 3); target
 * (E, M, 2); weight (E, M). with_depth: also Cz (E, M) = w |Jz|^2, wz (E, M) = w Jz . r,
 * Ej (E, M, 6) = Jj^T (w Jz) (the pose-depth coupling of pose j). */
void mcnd_ba_flow(const double *Gji, int64_t E, int64_t M, const double *zi, const double *rays,
                  const double *target, const double *weight, const double *cam, double delta,
                  int64_t with_depth, double *H, double *g, double *cost, double *Cz, double *wz,
                  double *Ej) {
    const double fx = cam[0], fy = cam[1];
    for (int64_t e = 0; e < E; e++) {
        const double *G = Gji + 16 * e;
        double *He = H + 36 * e, *ge = g + 6 * e, c = 0.0;
        zero_edge(He, ge);
        for (int64_t m = 0; m < M; m++) {
            int64_t q = e * M + m;
            double z = zi[q];
            Proj p;
            project(G, z, rays + 3 * m, cam, &p);
            double r0 = target[2 * q] - p.u, r1 = target[2 * q + 1] - p.v;
            double n = sqrt(r0 * r0 + r1 * r1);
            double w = huber(n, weight[q], p.valid, delta);
            if (with_depth) {
                Cz[q] = wz[q] = 0.0;
                for (int k = 0; k < 6; k++) Ej[6 * q + k] = 0.0;
            }
            if (w == 0.0) continue;
            c += w * (r0 * r0 + r1 * r1);
            add_outer(He, ge, p.J0, w, r0);
            add_outer(He, ge, p.J1, w, r1);
            if (with_depth) {
                double s = -1.0 / (z * z);
                double dX = p.Rr[0] * s, dY = p.Rr[1] * s, dZ = p.Rr[2] * s;
                double Jz0 = fx * p.iz * (dX - p.x * dZ), Jz1 = fy * p.iz * (dY - p.y * dZ);
                Cz[q] = w * (Jz0 * Jz0 + Jz1 * Jz1);
                wz[q] = w * (Jz0 * r0 + Jz1 * r1);
                double a = w * Jz0, b = w * Jz1;
                for (int k = 0; k < 6; k++) Ej[6 * q + k] = p.J0[k] * a + p.J1[k] * b;
            }
        }
        mirror(He);
        cost[e] = c;
    }
}

/* Bilinear samples of frame j's C float32 planes (H x W each; img[j]: the address of its
 * first, cs floats apart) at (u, v), as dba.sample_bilinear:
 * clamped to [0, W - 1.001] x [0, H - 1.001], weights in float32. low: smallest channel-0
 * corner. Returns whether (u, v) is inside (a pixel from the border). */
static inline int sample(const int64_t *img, int64_t cs, int64_t C, int64_t j, int64_t Hh,
                         int64_t W, double u, double v, float *s, float *low) {
    double xx = u < 0 ? 0 : (u > W - 1.001 ? W - 1.001 : u);
    double yy = v < 0 ? 0 : (v > Hh - 1.001 ? Hh - 1.001 : v);
    double x0 = floor(xx), y0 = floor(yy);
    float ax = (float)(xx - x0), ay = (float)(yy - y0);
    int64_t base = (int64_t)y0 * W + (int64_t)x0;
    for (int64_t c = 0; c < C; c++) {
        const float *pl = (const float *)(intptr_t)img[j] + c * cs + base;
        float a00 = pl[0], a01 = pl[1], a10 = pl[W], a11 = pl[W + 1];
        s[c] = (a00 * (1 - ax) + a01 * ax) * (1 - ay) + (a10 * (1 - ax) + a11 * ax) * ay;
        if (c == 0 && low) {
            float m0 = a00 < a01 ? a00 : a01, m1 = a10 < a11 ? a10 : a11;
            *low = m0 < m1 ? m0 : m1;
        }
    }
    return (u >= 1) && (u <= W - 2) && (v >= 1) && (v <= Hh - 2);
}

/* Photometric edges (dba.photometric_normal_equations): z, ref (E, P) and valid (E, P)
 * of each edge's source points; img: each frame's 3 planes [grey, d/du, d/dv] (see sample);
 * jj (E,) target frames. */
void mcnd_ba_photo(const double *Gji, int64_t E, int64_t P, const double *z, const double *rays,
                   const double *ref, const uint8_t *valid, const int64_t *img, int64_t cs,
                   const int64_t *jj, int64_t Hh, int64_t W, const double *cam, double weight,
                   double delta, double *H, double *g, double *cost) {
    for (int64_t e = 0; e < E; e++) {
        const double *G = Gji + 16 * e;
        double *He = H + 36 * e, *ge = g + 6 * e, c = 0.0;
        zero_edge(He, ge);
        for (int64_t m = 0; m < P; m++) {
            int64_t q = e * P + m;
            Proj p;
            project(G, z[q], rays + 3 * m, cam, &p);
            if (!(p.valid && valid[q]) || !isfinite(p.u) || !isfinite(p.v)) continue;
            float s[3];
            int inside = sample(img, cs, 3, jj[e], Hh, W, p.u, p.v, s, 0);
            double r = ref[q] - (double)s[0];
            double w = huber(fabs(r), weight, inside, delta);
            if (w == 0.0) continue;
            c += w * r * r;
            double gu = s[1], gv = s[2], J[6];
            for (int k = 0; k < 6; k++) J[k] = gu * p.J0[k] + gv * p.J1[k];
            add_outer(He, ge, J, w, r);
        }
        mirror(He);
        cost[e] = c;
    }
}

/* Depth edges (dba._geometric): depth: each frame's [depth m, d/du, d/dv]; r = Z - D(uv);
 * mag (E, P): |r| where used, ok (E, P): used. */
void mcnd_ba_geo(const double *Gji, int64_t E, int64_t P, const double *z, const double *rays,
                 const uint8_t *valid, const int64_t *depth, int64_t cs, const int64_t *jj,
                 int64_t Hh, int64_t W, const double *cam, double weight, double delta,
                 double max_m, double max_grad, double *H, double *g, double *cost,
                 double *mag, uint8_t *ok) {
    for (int64_t e = 0; e < E; e++) {
        const double *G = Gji + 16 * e;
        double *He = H + 36 * e, *ge = g + 6 * e, c = 0.0;
        zero_edge(He, ge);
        for (int64_t m = 0; m < P; m++) {
            int64_t q = e * P + m;
            ok[q] = 0;
            mag[q] = 0.0;
            Proj p;
            project(G, z[q], rays + 3 * m, cam, &p);
            if (!(p.valid && valid[q]) || !isfinite(p.u) || !isfinite(p.v)) continue;
            float s[3], low;
            int inside = sample(depth, cs, 3, jj[e], Hh, W, p.u, p.v, s, &low);
            double gu = s[1], gv = s[2];
            double r = p.Z - (double)s[0], a = fabs(r);
            int used = inside && low > 0 && a < max_m && fabs(gu) < max_grad &&
                       fabs(gv) < max_grad;
            if (!used) continue;
            ok[q] = 1;
            mag[q] = a;
            double w = huber(a, weight, 1, delta);
            if (w == 0.0) continue;
            c += w * r * r;
            double J[6];
            for (int k = 0; k < 6; k++) J[k] = gu * p.J0[k] + gv * p.J1[k];
            J[2] -= 1.0;
            J[3] -= p.Y;
            J[4] += p.X;
            add_outer(He, ge, J, w, r);
        }
        mirror(He);
        cost[e] = c;
    }
}

/* The Schur complement's pose-pose update (dba.solve): for every two coupling blocks b, c of
 * the same source keyframe (bs[b] == bs[c]), S4[bp[b], bp[c]] -= F_b^T E_c over the M
 * depths; F, Eb: (nb, M, 6); S4: (N, N, 6, 6), updated in place. */
void mcnd_ba_schur(const double *F, const double *Eb, int64_t nb, int64_t M, const int64_t *bs,
                   const int64_t *bp, int64_t N, double *S4) {
    for (int64_t b = 0; b < nb; b++) {
        for (int64_t c = 0; c < nb; c++) {
            if (bs[b] != bs[c]) continue;
            double acc[36] = {0};
            const double *Fb = F + b * M * 6, *Ec = Eb + c * M * 6;
            for (int64_t m = 0; m < M; m++) {
                const double *f = Fb + 6 * m, *e = Ec + 6 * m;
                for (int i = 0; i < 6; i++)
                    for (int j = 0; j < 6; j++) acc[6 * i + j] += f[i] * e[j];
            }
            double *S = S4 + (bp[b] * N + bp[c]) * 36;
            for (int k = 0; k < 36; k++) S[k] -= acc[k];
        }
    }
}

/* CPU kernels of the field encodings: the hash grid's forward and table gradient, the
 * tri-plane's forward and plane gradient. One pass over the points (the hash grid's by blocks
 * of BLK points, whose corners sit in a small stack buffer), no (L, 8, N) index or weight
 * arrays. Built and loaded by mcnd/field/native.py
 * (plain C, no Python or torch headers; float32 arithmetic in the order of the torch
 * implementations in hashgrid.py and triplane.py, compiled without contraction, so the
 * values agree with them to float rounding of the accumulations).
 *
 * Layouts (all contiguous, row-major):
 *   x (N, 3) float32 in [-1, 1]; table (L, T, F) float32; res (L,) int64;
 *   dense (L,) uint8, dense levels first; out / grad_out (N, L * F) float32, level-major;
 *   grad_table (L, T, F) float32, accumulated into (the caller zeroes it).
 *   tri-plane: plane (and its gradient) (C, H * W) float32; out / g (N, C); both
 *   outputs accumulated into.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define P1 2654435761u
#define P2 805459861u

/* The hash grid works on blocks of BLK points: the corners' table indices and trilinear
 * weights of a whole block at one level are computed first, in loops over the block's points
 * (no branches, so the compiler vectorises them), then used point by point. Each index and
 * weight is the same expression as for one point alone (see _fused_index_weights), so the
 * values are the same bits. */
#define BLK 64

/* Table indices k[c * BLK + j] (in the level's table) and trilinear weights w[c * BLK + j]
 * of the 8 cell corners c = bx + 2 by + 4 bz of points x[j] (j < nb) at a level of
 * resolution r. */
static inline void block_corners(const float *restrict x, int64_t nb, int64_t r, int is_dense,
                                 uint32_t mask, uint32_t *restrict k, float *restrict w) {
    const float scale = (float)r;
    const float top = (float)(r - 1);
    const uint32_t r1 = (uint32_t)(r + 1);
    uint32_t lo[3][BLK], hi[3][BLK];
    float fr[3][BLK], gr[3][BLK];
    uint32_t stride = 1u;
    for (int d = 0; d < 3; d++) {
        /* dense: the cell's row-major index; else the spatial hash's per-axis product */
        const uint32_t p = is_dense ? stride : (d == 0 ? 1u : (d == 1 ? P1 : P2));
        for (int64_t j = 0; j < nb; j++) {
            float u = (x[3 * j + d] + 1.0f) * 0.5f;
            u = u > 0.0f ? u : 0.0f; /* NaN -> 0: no index out of range */
            u = u < 1.0f ? u : 1.0f;
            const float pos = u * scale;
            float cf = floorf(pos);
            cf = cf > top ? top : cf;
            fr[d][j] = pos - cf;
            gr[d][j] = 1.0f - fr[d][j];
            lo[d][j] = (uint32_t)(int32_t)cf * p;
            hi[d][j] = lo[d][j] + p;
        }
        stride *= r1;
    }
    for (int c = 0; c < 8; c++) {
        const uint32_t *tx = (c & 1) ? hi[0] : lo[0];
        const uint32_t *ty = (c & 2) ? hi[1] : lo[1];
        const uint32_t *tz = (c & 4) ? hi[2] : lo[2];
        const float *wx = (c & 1) ? fr[0] : gr[0];
        const float *wy = (c & 2) ? fr[1] : gr[1];
        const float *wz = (c & 4) ? fr[2] : gr[2];
        uint32_t *restrict kc = k + c * BLK;
        float *restrict wc = w + c * BLK;
        if (is_dense)
            for (int64_t j = 0; j < nb; j++) kc[j] = tx[j] + ty[j] + tz[j];
        else
            for (int64_t j = 0; j < nb; j++) kc[j] = (tx[j] ^ ty[j] ^ tz[j]) & mask;
        for (int64_t j = 0; j < nb; j++) wc[j] = (wx[j] * wy[j]) * wz[j];
    }
}

void mcnd_hash_forward(const float *x, int64_t n, const float *table, int64_t levels,
                       int64_t size, int64_t feats, const int64_t *res, const uint8_t *dense,
                       float *out) {
    const uint32_t mask = (uint32_t)(size - 1);
    const int64_t width = levels * feats;
    uint32_t k[8 * BLK];
    float w[8 * BLK];
    for (int64_t l = 0; l < levels; l++) {  /* level-major: one level's table in cache */
        const float *tl = table + l * size * feats;
        for (int64_t i0 = 0; i0 < n; i0 += BLK) {
            const int64_t nb = n - i0 < BLK ? n - i0 : BLK;
            block_corners(x + 3 * i0, nb, res[l], dense[l], mask, k, w);
            for (int64_t j = 0; j < nb; j++) {
                float *oi = out + width * (i0 + j) + l * feats;
                if (feats == 2) { /* the usual width: both features of a corner in one pass */
                    float a0 = 0.0f, a1 = 0.0f;
                    for (int c = 0; c < 8; c++) {
                        const float *t = tl + 2 * (int64_t)k[c * BLK + j];
                        const float wc = w[c * BLK + j];
                        a0 += t[0] * wc;
                        a1 += t[1] * wc;
                    }
                    oi[0] = a0, oi[1] = a1;
                    continue;
                }
                for (int64_t f = 0; f < feats; f++) {
                    float acc = 0.0f;
                    for (int c = 0; c < 8; c++)
                        acc += tl[(int64_t)k[c * BLK + j] * feats + f] * w[c * BLK + j];
                    oi[f] = acc;
                }
            }
        }
    }
}

void mcnd_hash_backward(const float *x, int64_t n, const float *grad_out, int64_t levels,
                        int64_t size, int64_t feats, const int64_t *res, const uint8_t *dense,
                        float *grad_table) {
    const uint32_t mask = (uint32_t)(size - 1);
    const int64_t width = levels * feats;
    uint32_t k[8 * BLK];
    float w[8 * BLK];
    for (int64_t l = 0; l < levels; l++) {  /* level-major: one level's table in cache */
        float *gl = grad_table + l * size * feats;
        for (int64_t i0 = 0; i0 < n; i0 += BLK) {
            const int64_t nb = n - i0 < BLK ? n - i0 : BLK;
            block_corners(x + 3 * i0, nb, res[l], dense[l], mask, k, w);
            for (int64_t j = 0; j < nb; j++) { /* points in order: the same sums as before */
                const float *gi = grad_out + width * (i0 + j) + l * feats;
                if (feats == 2) {
                    const float g0 = gi[0], g1 = gi[1];
                    for (int c = 0; c < 8; c++) {
                        float *gk = gl + 2 * (int64_t)k[c * BLK + j];
                        const float wc = w[c * BLK + j];
                        gk[0] += wc * g0;
                        gk[1] += wc * g1;
                    }
                    continue;
                }
                for (int c = 0; c < 8; c++) {
                    float *gk = gl + (int64_t)k[c * BLK + j] * feats;
                    for (int64_t f = 0; f < feats; f++) gk[f] += w[c * BLK + j] * gi[f];
                }
            }
        }
    }
}

/* Bilinear corners of point i on an (H, W) plane (see triplane._corners): idx[4], w[4]. */
static inline void plane_corners(const float *x, int64_t i, int64_t a, int64_t b, int64_t height,
                                 int64_t width, int64_t idx[4], float w[4]) {
    const float sx = (float)(0.5 * (double)(width - 1));
    const float sy = (float)(0.5 * (double)(height - 1));
    const float wmax = (float)(width - 1), hmax = (float)(height - 1);
    const float cxmax = (float)(width > 2 ? width - 2 : 0);
    const float cymax = (float)(height > 2 ? height - 2 : 0);
    float ix = (x[3 * i + a] + 1.0f) * sx;
    float iy = (x[3 * i + b] + 1.0f) * sy;
    ix = ix > 0.0f ? (ix < wmax ? ix : wmax) : 0.0f; /* NaN -> 0: no index out of range */
    iy = iy > 0.0f ? (iy < hmax ? iy : hmax) : 0.0f;
    float cx = floorf(ix), cy = floorf(iy);
    if (cx > cxmax) cx = cxmax;
    if (cy > cymax) cy = cymax;
    const float fx = ix - cx, fy = iy - cy;
    const float gx = 1.0f - fx, gy = 1.0f - fy;
    const int64_t i0 = (int64_t)cy * width + (int64_t)cx;
    idx[0] = i0, idx[1] = i0 + 1, idx[2] = i0 + width, idx[3] = i0 + width + 1;
    w[0] = gx * gy, w[1] = fx * gy, w[2] = gx * fy, w[3] = fx * fy;
}

/* out (N, C) += the bilinear samples (align_corners, border) of an (H, W) plane of C
 * channels, plane (C, H * W), at the points (x[:, a], x[:, b]). The plane is first copied
 * cell-major, (H * W, C), so that a corner's C channels are contiguous (one vector load,
 * not C loads H * W apart); each output element is summed in the same order as from the
 * channel-major plane, so the values are the same bits. */
void mcnd_plane_forward(const float *x, int64_t n, int64_t a, int64_t b, const float *plane,
                        int64_t channels, int64_t height, int64_t width, float *out) {
    const int64_t hw = height * width, C = channels;
    float *cm = malloc((size_t)(hw * C) * sizeof(float));
    if (cm == NULL) { /* no scratch: straight from the channel-major plane */
        for (int64_t i = 0; i < n; i++) {
            int64_t idx[4];
            float w[4];
            plane_corners(x, i, a, b, height, width, idx, w);
            float *oi = out + C * i;
            for (int64_t c = 0; c < C; c++) {
                const float *p = plane + c * hw;
                oi[c] += ((w[0] * p[idx[0]] + w[1] * p[idx[1]]) + w[2] * p[idx[2]]) +
                         w[3] * p[idx[3]];
            }
        }
        return;
    }
    for (int64_t c = 0; c < C; c++)
        for (int64_t j = 0; j < hw; j++) cm[j * C + c] = plane[c * hw + j];
    for (int64_t i = 0; i < n; i++) {
        int64_t idx[4];
        float w[4];
        plane_corners(x, i, a, b, height, width, idx, w);
        float *restrict oi = out + C * i;
        const float *restrict p0 = cm + idx[0] * C, *restrict p1 = cm + idx[1] * C;
        const float *restrict p2 = cm + idx[2] * C, *restrict p3 = cm + idx[3] * C;
        for (int64_t c = 0; c < C; c++)
            oi[c] += ((w[0] * p0[c] + w[1] * p1[c]) + w[2] * p2[c]) + w[3] * p3[c];
    }
    free(cm);
}

/* Plane gradient of one tri-plane sample: grad_plane (C, H * W) += the transpose of
 * mcnd_plane_forward applied to g (N, C). Accumulated cell-major, (H * W, C), then added
 * into grad_plane: every element gets its terms in the same order (points, then corners;
 * a point's four corners are distinct cells), so the values are the same bits. */
void mcnd_plane_backward(const float *x, int64_t n, int64_t a, int64_t b, const float *g,
                         int64_t channels, int64_t height, int64_t width, float *grad_plane) {
    const int64_t hw = height * width, C = channels;
    float *acc = malloc((size_t)(hw * C) * sizeof(float));
    if (acc == NULL) { /* no scratch: straight into the channel-major gradient */
        for (int64_t i = 0; i < n; i++) {
            int64_t idx[4];
            float w[4];
            plane_corners(x, i, a, b, height, width, idx, w);
            const float *gi = g + C * i;
            for (int64_t c = 0; c < C; c++) {
                float *gp = grad_plane + c * hw;
                const float v = gi[c];
                for (int k = 0; k < 4; k++) gp[idx[k]] += w[k] * v;
            }
        }
        return;
    }
    for (int64_t c = 0; c < C; c++) /* the caller's values first: += keeps its meaning */
        for (int64_t j = 0; j < hw; j++) acc[j * C + c] = grad_plane[c * hw + j];
    for (int64_t i = 0; i < n; i++) {
        int64_t idx[4];
        float w[4];
        plane_corners(x, i, a, b, height, width, idx, w);
        const float *restrict gi = g + C * i;
        for (int k = 0; k < 4; k++) {
            float *restrict ak = acc + idx[k] * C;
            const float wk = w[k];
            for (int64_t c = 0; c < C; c++) ak[c] += wk * gi[c];
        }
    }
    for (int64_t c = 0; c < C; c++)
        for (int64_t j = 0; j < hw; j++) grad_plane[c * hw + j] = acc[j * C + c];
    free(acc);
}

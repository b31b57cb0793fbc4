// EWA projection of 3D Gaussians (forward and backward). Mirrors project() in
// h2g_points/render/_torch_impl.py. The math is written once for a "lane type" U, either a scalar or a
// SIMD vector of L splats (simd.h); the kernels run it on batches of L splats (AoS in and out).
#include <algorithm>
#include <cmath>

#include "rasterize.h"
#include "simd.h"

namespace h2g {

int num_threads() {
#ifdef H2G_HAVE_OPENMP
    return omp_get_max_threads();
#else
    return 1;
#endif
}

Camera make_camera(const double* vm, const double* K, int width, int height, double near) {
    Camera c{};
    for (int r = 0; r < 3; ++r) {
        for (int k = 0; k < 3; ++k) c.R[3 * r + k] = vm[4 * r + k];
        c.t[r] = vm[4 * r + 3];
    }
    c.fx = K[0];
    c.fy = K[4];
    c.cx = K[2];
    c.cy = K[5];
    c.width = width;
    c.height = height;
    c.near = near;
    const double tan_x = 0.5 * width / c.fx, tan_y = 0.5 * height / c.fy;
    c.lim_x_neg = c.cx / c.fx + (FOV_CLAMP - 1.0) * tan_x;
    c.lim_x_pos = (width - c.cx) / c.fx + (FOV_CLAMP - 1.0) * tan_x;
    c.lim_y_neg = c.cy / c.fy + (FOV_CLAMP - 1.0) * tan_y;
    c.lim_y_pos = (height - c.cy) / c.fy + (FOV_CLAMP - 1.0) * tan_y;
    return c;
}

namespace {

using simd::Simd;
using simd::vfloor;
using simd::vsqrt;

template <typename T>
struct CamT {  // camera constants cast once to T
    T R[9], t[3], fx, fy, cx, cy, near, lxn, lxp, lyn, lyp;
    explicit CamT(const Camera& c) {
        for (int i = 0; i < 9; ++i) R[i] = T(c.R[i]);
        for (int i = 0; i < 3; ++i) t[i] = T(c.t[i]);
        fx = T(c.fx), fy = T(c.fy), cx = T(c.cx), cy = T(c.cy), near = T(c.near);
        lxn = T(c.lim_x_neg), lxp = T(c.lim_x_pos), lyn = T(c.lim_y_neg), lyp = T(c.lim_y_pos);
    }
};

template <typename U>
inline U vmin(U a, U b) {
    return a < b ? a : b;
}
template <typename U>
inline U vmax(U a, U b) {
    return a < b ? b : a;
}

// intermediate quantities of one splat's (or L splats') projection; the backward recomputes them
template <typename U>
struct Proj {
    using B = decltype(U{} < U{});
    U p[3];     // camera-space mean
    U qn[4];    // unit quaternion
    U qnorm;    // |q|
    U R[9];     // rotation, row-major
    U M[9];     // R diag(s)
    U S[9];     // camera-space covariance W Sigma W^T
    U J[6];     // 2x3 Jacobian
    B clx, cly;  // x/z, y/z clamped
    U tx, ty;
    U a, b, c;  // 2D covariance incl. the low-pass
};

template <typename U, typename T>
inline void compute(const U m[3], const U q[4], const U s[3], const CamT<T>& cam, Proj<U>& P) {
    for (int r = 0; r < 3; ++r)
        P.p[r] = cam.R[3 * r] * m[0] + cam.R[3 * r + 1] * m[1] + cam.R[3 * r + 2] * m[2] + cam.t[r];
    P.qnorm = vsqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    const U inv = T(1) / P.qnorm;
    for (int i = 0; i < 4; ++i) P.qn[i] = q[i] * inv;
    const U w = P.qn[0], x = P.qn[1], y = P.qn[2], z = P.qn[3];
    P.R[0] = 1 - 2 * (y * y + z * z), P.R[1] = 2 * (x * y - w * z), P.R[2] = 2 * (x * z + w * y);
    P.R[3] = 2 * (x * y + w * z), P.R[4] = 1 - 2 * (x * x + z * z), P.R[5] = 2 * (y * z - w * x);
    P.R[6] = 2 * (x * z - w * y), P.R[7] = 2 * (y * z + w * x), P.R[8] = 1 - 2 * (x * x + y * y);
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) P.M[3 * r + k] = P.R[3 * r + k] * s[k];
    U Sig[9], WS[9];
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            Sig[3 * r + k] = P.M[3 * r] * P.M[3 * k] + P.M[3 * r + 1] * P.M[3 * k + 1] + P.M[3 * r + 2] * P.M[3 * k + 2];
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            WS[3 * r + k] = cam.R[3 * r] * Sig[k] + cam.R[3 * r + 1] * Sig[3 + k] + cam.R[3 * r + 2] * Sig[6 + k];
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            P.S[3 * r + k] = WS[3 * r] * cam.R[3 * k] + WS[3 * r + 1] * cam.R[3 * k + 1] + WS[3 * r + 2] * cam.R[3 * k + 2];
    const U px = P.p[0], py = P.p[1], pz = P.p[2];
    const U rx = px / pz, ry = py / pz;
    P.clx = (rx < -cam.lxn) | (rx > cam.lxp);
    P.cly = (ry < -cam.lyn) | (ry > cam.lyp);
    P.tx = pz * vmin(vmax(rx, U{} - cam.lxn), U{} + cam.lxp);
    P.ty = pz * vmin(vmax(ry, U{} - cam.lyn), U{} + cam.lyp);
    const U iz = T(1) / pz;
    P.J[0] = cam.fx * iz, P.J[1] = U{}, P.J[2] = -cam.fx * P.tx * (iz * iz);
    P.J[3] = U{}, P.J[4] = cam.fy * iz, P.J[5] = -cam.fy * P.ty * (iz * iz);
    U JS[6];
    for (int r = 0; r < 2; ++r)
        for (int k = 0; k < 3; ++k)
            JS[3 * r + k] = P.J[3 * r] * P.S[k] + P.J[3 * r + 1] * P.S[3 + k] + P.J[3 * r + 2] * P.S[6 + k];
    P.a = JS[0] * P.J[0] + JS[1] * P.J[1] + JS[2] * P.J[2] + T(EPS2D);
    P.b = JS[0] * P.J[3] + JS[1] * P.J[4] + JS[2] * P.J[5];
    P.c = JS[3] * P.J[3] + JS[4] * P.J[4] + JS[5] * P.J[5] + T(EPS2D);
}

// load L splats' rows (indices past n repeat the last splat) as lane vectors
template <typename T, int K>
inline void load_rows(const T* a, int64_t i0, int cnt, typename Simd<T>::V out[K]) {
    for (int l = 0; l < Simd<T>::L; ++l) {
        const T* row = a + K * (i0 + std::min(l, cnt - 1));
        for (int k = 0; k < K; ++k) out[k][l] = row[k];
    }
}

}  // namespace

template <typename T>
void project_fwd(int64_t n, const T* means, const T* quats, const T* scales, const Camera& camera,
                 T* mean2d, T* conic, T* depth, int32_t* rect, int threads) {
    using V = typename Simd<T>::V;
    constexpr int L = Simd<T>::L;
    const CamT<T> cam(camera);
    const T tiles_x = T(camera.tiles_x()), tiles_y = T(camera.tiles_y());
    const int64_t batches = (n + L - 1) / L;
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t bi = 0; bi < batches; ++bi) {
        const int64_t i0 = bi * L;
        const int cnt = int(std::min<int64_t>(L, n - i0));
        V m[3], q[4], s[3];
        load_rows<T, 3>(means, i0, cnt, m);
        load_rows<T, 4>(quats, i0, cnt, q);
        load_rows<T, 3>(scales, i0, cnt, s);
        Proj<V> P;
        compute(m, q, s, cam, P);
        const V det = P.a * P.c - P.b * P.b;
        const V z = P.p[2];
        const V iz = T(1) / z;
        const V u = cam.fx * P.p[0] * iz + cam.cx, v = cam.fy * P.p[1] * iz + cam.cy;
        const V ex = T(EXTENT_SIGMA) * vsqrt(P.a), ey = T(EXTENT_SIGMA) * vsqrt(P.c);
        const T inv_tile = T(1) / T(TILE);  // exact: TILE is a power of two
        const V zero = V{};
        const V x0 = vmin(vmax(vfloor((u - ex) * inv_tile), zero), zero + tiles_x);
        const V x1 = vmin(vmax(vfloor((u + ex) * inv_tile) + 1, zero), zero + tiles_x);
        const V y0 = vmin(vmax(vfloor((v - ey) * inv_tile), zero), zero + tiles_y);
        const V y1 = vmin(vmax(vfloor((v + ey) * inv_tile) + 1, zero), zero + tiles_y);
        const auto keep = (z > cam.near) & (det > T(0)) & (x1 > x0) & (y1 > y0);
        const V idet = T(1) / det;
        const V ca = keep ? P.c * idet : zero, cb = keep ? -P.b * idet : zero, cc = keep ? P.a * idet : zero;
        const V uu = keep ? u : zero, vv = keep ? v : zero, zz = keep ? z : zero;
        for (int l = 0; l < cnt; ++l) {
            const int64_t i = i0 + l;
            int32_t* rc = rect + 4 * i;
            const bool k = keep[l] != 0;
            rc[0] = k ? int32_t(x0[l]) : 0;
            rc[1] = k ? int32_t(y0[l]) : 0;
            rc[2] = k ? int32_t(x1[l]) : 0;
            rc[3] = k ? int32_t(y1[l]) : 0;
            mean2d[2 * i] = uu[l], mean2d[2 * i + 1] = vv[l];
            conic[3 * i] = ca[l], conic[3 * i + 1] = cb[l], conic[3 * i + 2] = cc[l];
            depth[i] = zz[l];
        }
    }
}

template <typename T>
void project_bwd(int64_t n, const T* means, const T* quats, const T* scales, const Camera& camera,
                 const int32_t* rect, const T* v_mean2d, const T* v_conic, const T* v_depth, T* v_means,
                 T* v_quats, T* v_scales, int threads) {
    using V = typename Simd<T>::V;
    constexpr int L = Simd<T>::L;
    const CamT<T> cam(camera);
    const int64_t batches = (n + L - 1) / L;
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t bi = 0; bi < batches; ++bi) {
        const int64_t i0 = bi * L;
        const int cnt = int(std::min<int64_t>(L, n - i0));
        bool any_kept = false;
        for (int l = 0; l < cnt; ++l) {
            const int32_t* rc = rect + 4 * (i0 + l);
            any_kept |= rc[2] > rc[0] && rc[3] > rc[1];
        }
        if (!any_kept) {  // all culled in the forward: zero gradients
            std::fill(v_means + 3 * i0, v_means + 3 * (i0 + cnt), T(0));
            std::fill(v_quats + 4 * i0, v_quats + 4 * (i0 + cnt), T(0));
            std::fill(v_scales + 3 * i0, v_scales + 3 * (i0 + cnt), T(0));
            continue;
        }
        V m[3], q[4], s[3], gc[3], g2[2], gd[1];
        load_rows<T, 3>(means, i0, cnt, m);
        load_rows<T, 4>(quats, i0, cnt, q);
        load_rows<T, 3>(scales, i0, cnt, s);
        load_rows<T, 3>(v_conic, i0, cnt, gc);
        load_rows<T, 2>(v_mean2d, i0, cnt, g2);
        load_rows<T, 1>(v_depth, i0, cnt, gd);
        Proj<V> P;
        compute(m, q, s, cam, P);
        const V det = P.a * P.c - P.b * P.b;
        const V x = P.p[0], y = P.p[1], z = P.p[2];

        // conic = inverse(cov): v_cov = -Q G Q, G the symmetric cotangent of Q = [[A, B], [B, C]]
        const V idet = T(1) / det;
        const V qa = P.c * idet, qb = -P.b * idet, qc = P.a * idet;
        const V ga = gc[0], gb = T(0.5) * gc[1], gcc = gc[2];
        const V m00 = qa * ga + qb * gb, m01 = qa * gb + qb * gcc;
        const V m10 = qb * ga + qc * gb, m11 = qb * gb + qc * gcc;
        const V vca = -(m00 * qa + m01 * qb);
        const V vcb = -(m00 * qb + m01 * qc);
        const V vcc = -(m10 * qb + m11 * qc);
        const V Vc[4] = {vca, vcb, vcb, vcc};  // full symmetric 2x2 cotangent of cov

        // cov = J S J^T: v_S = J^T Vc J, v_J = 2 Vc J S
        V VJ[6];
        for (int r = 0; r < 2; ++r)
            for (int k = 0; k < 3; ++k) VJ[3 * r + k] = Vc[2 * r] * P.J[k] + Vc[2 * r + 1] * P.J[3 + k];
        V vS[9];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k) vS[3 * r + k] = P.J[r] * VJ[k] + P.J[3 + r] * VJ[3 + k];
        V vJ[6];
        for (int r = 0; r < 2; ++r)
            for (int k = 0; k < 3; ++k)
                vJ[3 * r + k] = 2 * (VJ[3 * r] * P.S[k] + VJ[3 * r + 1] * P.S[3 + k] + VJ[3 * r + 2] * P.S[6 + k]);

        // camera-space mean
        const V vu = g2[0], vv = g2[1];
        const V iz = T(1) / z, iz2 = iz * iz, iz3 = iz2 * iz;
        V vx = vu * cam.fx * iz, vy = vv * cam.fy * iz;
        V vz = -(vu * cam.fx * x + vv * cam.fy * y) * iz2 + gd[0];
        vz += vJ[0] * (-cam.fx * iz2) + vJ[4] * (-cam.fy * iz2);
        // J[0][2] = -fx tx / z^2 with tx = x (free) or z * limit (clamped)
        vx += P.clx ? V{} : vJ[2] * (-cam.fx * iz2);
        vz += vJ[2] * cam.fx * P.tx * iz3 * (P.clx ? V{} + T(1) : V{} + T(2));
        vy += P.cly ? V{} : vJ[5] * (-cam.fy * iz2);
        vz += vJ[5] * cam.fy * P.ty * iz3 * (P.cly ? V{} + T(1) : V{} + T(2));
        V gm[3];
        for (int k = 0; k < 3; ++k) gm[k] = cam.R[k] * vx + cam.R[3 + k] * vy + cam.R[6 + k] * vz;

        // S = W Sigma W^T: v_Sigma = W^T vS W
        V tmp[9], vSig[9];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k)
                tmp[3 * r + k] = cam.R[r] * vS[k] + cam.R[3 + r] * vS[3 + k] + cam.R[6 + r] * vS[6 + k];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k)
                vSig[3 * r + k] = tmp[3 * r] * cam.R[k] + tmp[3 * r + 1] * cam.R[3 + k] + tmp[3 * r + 2] * cam.R[6 + k];
        // Sigma = M M^T: v_M = (vSig + vSig^T) M
        V vM[9];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k)
                vM[3 * r + k] = (vSig[3 * r] + vSig[r]) * P.M[k] + (vSig[3 * r + 1] + vSig[3 + r]) * P.M[3 + k] +
                                (vSig[3 * r + 2] + vSig[6 + r]) * P.M[6 + k];
        // M = R diag(s)
        V gs[3], G[9];
        for (int k = 0; k < 3; ++k) {
            gs[k] = vM[k] * P.R[k] + vM[3 + k] * P.R[3 + k] + vM[6 + k] * P.R[6 + k];
            for (int r = 0; r < 3; ++r) G[3 * r + k] = vM[3 * r + k] * s[k];
        }
        // R(qn)
        const V w = P.qn[0], qx = P.qn[1], qy = P.qn[2], qz = P.qn[3];
        V vq[4];
        vq[0] = 2 * (qx * (G[7] - G[5]) + qy * (G[2] - G[6]) + qz * (G[3] - G[1]));
        vq[1] = 2 * (qy * (G[1] + G[3]) + qz * (G[2] + G[6]) + w * (G[7] - G[5])) - 4 * qx * (G[4] + G[8]);
        vq[2] = 2 * (qx * (G[1] + G[3]) + qz * (G[5] + G[7]) + w * (G[2] - G[6])) - 4 * qy * (G[0] + G[8]);
        vq[3] = 2 * (qx * (G[2] + G[6]) + qy * (G[5] + G[7]) + w * (G[3] - G[1])) - 4 * qz * (G[0] + G[4]);
        // qn = q / |q|
        const V dot = vq[0] * w + vq[1] * qx + vq[2] * qy + vq[3] * qz;
        const V iq = T(1) / P.qnorm;
        V gq[4];
        for (int k = 0; k < 4; ++k) gq[k] = (vq[k] - P.qn[k] * dot) * iq;

        for (int l = 0; l < cnt; ++l) {
            const int64_t i = i0 + l;
            const int32_t* rc = rect + 4 * i;
            const bool kept = rc[2] > rc[0] && rc[3] > rc[1];
            for (int k = 0; k < 3; ++k) v_means[3 * i + k] = kept ? gm[k][l] : T(0);
            for (int k = 0; k < 4; ++k) v_quats[4 * i + k] = kept ? gq[k][l] : T(0);
            for (int k = 0; k < 3; ++k) v_scales[3 * i + k] = kept ? gs[k][l] : T(0);
        }
    }
}

template <typename T>
void check_splats(int64_t n, int channels, const T* means, const T* quats, const T* scales, const T* opacities,
                  const T* values, int64_t counts[8]) {
    // x - x == 0 exactly when x is finite (NaN and inf give NaN); written to vectorise
    auto nonfinite = [](const T* a, int64_t m) {
        int64_t bad = 0;
        // the [N, C] values are the big one: two cores read it about twice as fast as one
#pragma omp parallel for schedule(static) reduction(+ : bad) if (m > (1 << 18))
        for (int64_t i = 0; i < m; ++i) bad += !(a[i] - a[i] == T(0));
        return bad;
    };
    counts[0] = nonfinite(means, 3 * n);
    counts[1] = nonfinite(quats, 4 * n);
    counts[2] = nonfinite(scales, 3 * n);
    counts[3] = nonfinite(opacities, n);
    counts[4] = nonfinite(values, n * channels);
    int64_t neg = 0, out = 0, zero = 0;
    for (int64_t i = 0; i < 3 * n; ++i) neg += scales[i] < T(0);
    for (int64_t i = 0; i < n; ++i) out += (opacities[i] < T(0)) | (opacities[i] > T(1));
    for (int64_t i = 0; i < n; ++i) {
        const T* q = quats + 4 * i;
        zero += (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]) == T(0);
    }
    counts[5] = neg, counts[6] = out, counts[7] = zero;
}

template void check_splats<float>(int64_t, int, const float*, const float*, const float*, const float*,
                                  const float*, int64_t*);
template void check_splats<double>(int64_t, int, const double*, const double*, const double*, const double*,
                                   const double*, int64_t*);
template void project_fwd<float>(int64_t, const float*, const float*, const float*, const Camera&, float*,
                                 float*, float*, int32_t*, int);
template void project_fwd<double>(int64_t, const double*, const double*, const double*, const Camera&,
                                  double*, double*, double*, int32_t*, int);
template void project_bwd<float>(int64_t, const float*, const float*, const float*, const Camera&,
                                 const int32_t*, const float*, const float*, const float*, float*, float*,
                                 float*, int);
template void project_bwd<double>(int64_t, const double*, const double*, const double*, const Camera&,
                                  const int32_t*, const double*, const double*, const double*, double*,
                                  double*, double*, int);

}  // namespace h2g

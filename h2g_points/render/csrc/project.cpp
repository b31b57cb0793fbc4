// EWA projection of 3D Gaussians (forward and backward), one splat per loop iteration.
// Mirrors project() in h2g_points/render/_torch_impl.py.
#include <algorithm>
#include <cmath>

#include "rasterize.h"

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

// rotation from a unit quaternion (w, x, y, z), row-major
template <typename T>
inline void quat_to_rot(const T q[4], T R[9]) {
    const T w = q[0], x = q[1], y = q[2], z = q[3];
    R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

// intermediate quantities of one splat's projection (recomputed by the backward)
template <typename T>
struct Proj {
    T p[3];       // camera-space mean
    T qn[4];      // unit quaternion
    T qnorm;      // |q|
    T R[9];       // rotation
    T M[9];       // R diag(s)
    T S[9];       // camera-space covariance W Sigma W^T
    T J[6];       // 2x3 Jacobian
    bool clx, cly;  // x/z, y/z clamped
    T tx, ty;
    T a, b, c;    // 2D covariance incl. low-pass
};

template <typename T>
inline bool front(const T* m, const CamT<T>& cam, T p[3]) {
    for (int r = 0; r < 3; ++r)
        p[r] = cam.R[3 * r] * m[0] + cam.R[3 * r + 1] * m[1] + cam.R[3 * r + 2] * m[2] + cam.t[r];
    return p[2] > cam.near;
}

template <typename T>
inline void compute(const T* q, const T* s, const CamT<T>& cam, Proj<T>& P) {
    P.qnorm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int i = 0; i < 4; ++i) P.qn[i] = q[i] / P.qnorm;
    quat_to_rot(P.qn, P.R);
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) P.M[3 * r + k] = P.R[3 * r + k] * s[k];
    T Sig[9], WS[9];
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            Sig[3 * r + k] = P.M[3 * r] * P.M[3 * k] + P.M[3 * r + 1] * P.M[3 * k + 1] + P.M[3 * r + 2] * P.M[3 * k + 2];
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            WS[3 * r + k] = cam.R[3 * r] * Sig[k] + cam.R[3 * r + 1] * Sig[3 + k] + cam.R[3 * r + 2] * Sig[6 + k];
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            P.S[3 * r + k] = WS[3 * r] * cam.R[3 * k] + WS[3 * r + 1] * cam.R[3 * k + 1] + WS[3 * r + 2] * cam.R[3 * k + 2];
    const T x = P.p[0], y = P.p[1], z = P.p[2];
    const T rx = x / z, ry = y / z;
    P.clx = rx < -cam.lxn || rx > cam.lxp;
    P.cly = ry < -cam.lyn || ry > cam.lyp;
    P.tx = z * std::min(std::max(rx, -cam.lxn), cam.lxp);
    P.ty = z * std::min(std::max(ry, -cam.lyn), cam.lyp);
    P.J[0] = cam.fx / z, P.J[1] = 0, P.J[2] = -cam.fx * P.tx / (z * z);
    P.J[3] = 0, P.J[4] = cam.fy / z, P.J[5] = -cam.fy * P.ty / (z * z);
    T JS[6];
    for (int r = 0; r < 2; ++r)
        for (int k = 0; k < 3; ++k)
            JS[3 * r + k] = P.J[3 * r] * P.S[k] + P.J[3 * r + 1] * P.S[3 + k] + P.J[3 * r + 2] * P.S[6 + k];
    P.a = JS[0] * P.J[0] + JS[1] * P.J[1] + JS[2] * P.J[2] + T(EPS2D);
    P.b = JS[0] * P.J[3] + JS[1] * P.J[4] + JS[2] * P.J[5];
    P.c = JS[3] * P.J[3] + JS[4] * P.J[4] + JS[5] * P.J[5] + T(EPS2D);
}

}  // namespace

template <typename T>
void project_fwd(int64_t n, const T* means, const T* quats, const T* scales, const Camera& camera,
                 T* mean2d, T* conic, T* depth, int32_t* rect, int threads) {
    const CamT<T> cam(camera);
    const T tiles_x = T(camera.tiles_x()), tiles_y = T(camera.tiles_y());
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t i = 0; i < n; ++i) {
        Proj<T> P;
        int32_t* rc = rect + 4 * i;
        rc[0] = rc[1] = rc[2] = rc[3] = 0;
        mean2d[2 * i] = mean2d[2 * i + 1] = 0;
        conic[3 * i] = conic[3 * i + 1] = conic[3 * i + 2] = 0;
        depth[i] = 0;
        if (!front(means + 3 * i, cam, P.p)) continue;
        compute(quats + 4 * i, scales + 3 * i, cam, P);
        const T det = P.a * P.c - P.b * P.b;
        if (!(det > 0)) continue;
        const T z = P.p[2];
        const T u = cam.fx * P.p[0] / z + cam.cx, v = cam.fy * P.p[1] / z + cam.cy;
        const T ex = T(EXTENT_SIGMA) * std::sqrt(P.a), ey = T(EXTENT_SIGMA) * std::sqrt(P.c);
        const T t = T(TILE);
        const T x0 = std::min(std::max(std::floor((u - ex) / t), T(0)), tiles_x);
        const T x1 = std::min(std::max(std::floor((u + ex) / t) + 1, T(0)), tiles_x);
        const T y0 = std::min(std::max(std::floor((v - ey) / t), T(0)), tiles_y);
        const T y1 = std::min(std::max(std::floor((v + ey) / t) + 1, T(0)), tiles_y);
        if (!(x1 > x0 && y1 > y0)) continue;
        rc[0] = int32_t(x0), rc[1] = int32_t(y0), rc[2] = int32_t(x1), rc[3] = int32_t(y1);
        mean2d[2 * i] = u, mean2d[2 * i + 1] = v;
        conic[3 * i] = P.c / det, conic[3 * i + 1] = -P.b / det, conic[3 * i + 2] = P.a / det;
        depth[i] = z;
    }
}

template <typename T>
void project_bwd(int64_t n, const T* means, const T* quats, const T* scales, const Camera& camera,
                 const int32_t* rect, const T* v_mean2d, const T* v_conic, const T* v_depth, T* v_means,
                 T* v_quats, T* v_scales, int threads) {
    const CamT<T> cam(camera);
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t i = 0; i < n; ++i) {
        T* gm = v_means + 3 * i;
        T* gq = v_quats + 4 * i;
        T* gs = v_scales + 3 * i;
        for (int k = 0; k < 3; ++k) gm[k] = gs[k] = 0;
        for (int k = 0; k < 4; ++k) gq[k] = 0;
        const int32_t* rc = rect + 4 * i;
        if (!(rc[2] > rc[0] && rc[3] > rc[1])) continue;  // culled in the forward
        Proj<T> P;
        front(means + 3 * i, cam, P.p);
        const T* s = scales + 3 * i;
        compute(quats + 4 * i, s, cam, P);
        const T det = P.a * P.c - P.b * P.b;
        const T x = P.p[0], y = P.p[1], z = P.p[2];

        // conic = inverse(cov): v_cov = -Q G Q, G the symmetric cotangent of Q = [[A, B], [B, C]]
        const T qa = P.c / det, qb = -P.b / det, qc = P.a / det;
        const T ga = v_conic[3 * i], gb = T(0.5) * v_conic[3 * i + 1], gc = v_conic[3 * i + 2];
        // Q G
        const T m00 = qa * ga + qb * gb, m01 = qa * gb + qb * gc;
        const T m10 = qb * ga + qc * gb, m11 = qb * gb + qc * gc;
        const T vca = -(m00 * qa + m01 * qb);
        const T vcb = -(m00 * qb + m01 * qc);  // = -(m10 qa + m11 qb) by symmetry
        const T vcc = -(m10 * qb + m11 * qc);
        const T Vc[4] = {vca, vcb, vcb, vcc};  // full symmetric 2x2 cotangent of cov

        // cov = J S J^T: v_S = J^T Vc J, v_J = 2 Vc J S
        T VJ[6];  // Vc J  (2x3)
        for (int r = 0; r < 2; ++r)
            for (int k = 0; k < 3; ++k) VJ[3 * r + k] = Vc[2 * r] * P.J[k] + Vc[2 * r + 1] * P.J[3 + k];
        T vS[9];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k) vS[3 * r + k] = P.J[r] * VJ[k] + P.J[3 + r] * VJ[3 + k];
        T vJ[6];
        for (int r = 0; r < 2; ++r)
            for (int k = 0; k < 3; ++k)
                vJ[3 * r + k] = 2 * (VJ[3 * r] * P.S[k] + VJ[3 * r + 1] * P.S[3 + k] + VJ[3 * r + 2] * P.S[6 + k]);

        // camera-space mean
        const T vu = v_mean2d[2 * i], vv = v_mean2d[2 * i + 1];
        const T z2 = z * z, z3 = z2 * z;
        T vx = vu * cam.fx / z, vy = vv * cam.fy / z;
        T vz = -(vu * cam.fx * x + vv * cam.fy * y) / z2 + v_depth[i];
        vz += vJ[0] * (-cam.fx / z2) + vJ[4] * (-cam.fy / z2);
        if (P.clx) {
            vz += vJ[2] * cam.fx * P.tx / z3;
        } else {
            vx += vJ[2] * (-cam.fx / z2);
            vz += vJ[2] * 2 * cam.fx * P.tx / z3;
        }
        if (P.cly) {
            vz += vJ[5] * cam.fy * P.ty / z3;
        } else {
            vy += vJ[5] * (-cam.fy / z2);
            vz += vJ[5] * 2 * cam.fy * P.ty / z3;
        }
        // means: p = W m + t
        for (int k = 0; k < 3; ++k) gm[k] = cam.R[k] * vx + cam.R[3 + k] * vy + cam.R[6 + k] * vz;

        // S = W Sigma W^T: v_Sigma = W^T vS W
        T tmp[9], vSig[9];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k)
                tmp[3 * r + k] = cam.R[r] * vS[k] + cam.R[3 + r] * vS[3 + k] + cam.R[6 + r] * vS[6 + k];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k)
                vSig[3 * r + k] = tmp[3 * r] * cam.R[k] + tmp[3 * r + 1] * cam.R[3 + k] + tmp[3 * r + 2] * cam.R[6 + k];
        // Sigma = M M^T: v_M = (vSig + vSig^T) M
        T vM[9];
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k) {
                T acc = 0;
                for (int l = 0; l < 3; ++l) acc += (vSig[3 * r + l] + vSig[3 * l + r]) * P.M[3 * l + k];
                vM[3 * r + k] = acc;
            }
        // M = R diag(s)
        T G[9];
        for (int k = 0; k < 3; ++k) {
            gs[k] = vM[k] * P.R[k] + vM[3 + k] * P.R[3 + k] + vM[6 + k] * P.R[6 + k];
            for (int r = 0; r < 3; ++r) G[3 * r + k] = vM[3 * r + k] * s[k];
        }
        // R(qn)
        const T w = P.qn[0], qx = P.qn[1], qy = P.qn[2], qz = P.qn[3];
        T vq[4];
        vq[0] = 2 * (qx * (G[7] - G[5]) + qy * (G[2] - G[6]) + qz * (G[3] - G[1]));
        vq[1] = 2 * (qy * (G[1] + G[3]) + qz * (G[2] + G[6]) + w * (G[7] - G[5])) - 4 * qx * (G[4] + G[8]);
        vq[2] = 2 * (qx * (G[1] + G[3]) + qz * (G[5] + G[7]) + w * (G[2] - G[6])) - 4 * qy * (G[0] + G[8]);
        vq[3] = 2 * (qx * (G[2] + G[6]) + qy * (G[5] + G[7]) + w * (G[3] - G[1])) - 4 * qz * (G[0] + G[4]);
        // qn = q / |q|
        const T dot = vq[0] * w + vq[1] * qx + vq[2] * qy + vq[3] * qz;
        for (int k = 0; k < 4; ++k) gq[k] = (vq[k] - P.qn[k] * dot) / P.qnorm;
    }
}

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

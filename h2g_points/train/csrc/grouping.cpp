// Kernels of the grouping stage (stage 2) over raw buffers, with pybind11 bindings (numpy in and out,
// no torch). The specification is the pure-torch code they replace (h2g_points/train/losses.py
// _RayTerms, h2g_points/train/grouping.py _scatter_rows, h2g_points/train/optim.py RowSparseAdam);
// tests/test_grouping_fast.py compares them.
//
// Shapes (row-major, contiguous): B rays, M observed leaves, K contributors per ray, d per-splat
// dimension, R touched rows, N splats.
//
//   leaf_angle   a [B,M] f64, r2 [B], s0 [B], p0 [M], rp [M] (f64), inv [B] i64
//                -> mean over rays of -log softmax_m(-theta(p_m, s_b) / tau)[inv_b], and for an
//                upstream gradient of 1: g_a [B,M], coef [B] (along ss_b), g_p0 [M], g_rp [M]
//   ray_stats    ss [B,D] -> ss64 [B,D] f64, |ss_b| [B] f64, per-leaf sums V [M,D] f64
//   scatter_rows grad_h [B,d], local [B,K] i64 (R = padding), w [B,K] -> out [R,d] (accumulated)
//   row_adam     Adam with decoupled weight decay on the rows `rows` of param [N,d] (in place)
//
// theta = atan2(perp, radial) with perp^2 = r2 - a^2 and radial = sqrt(c) (p0 a - s0 rp) formed in
// double (they cancel for nearby pairs); 0 where the pair coincides (perp^2 + (a - rp)^2 <= (rel p0)^2).
// With float gradients, perp and radial are rounded to float before atan2 and the rest runs in float,
// as the torch reference does; atan2 and exp are then branch-free polynomials (atan2 error < 1e-7 rad)
// evaluated in explicit vectors of the register width over the M leaves.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "simd.h"

#ifdef H2G_HAVE_OPENMP
#include <omp.h>
#endif

namespace py = pybind11;

namespace {

constexpr double NORM_SQ_FLOOR = 1e-30;  // h2g_points.geometry.lorentz.NORM_SQ_FLOOR

int resolve_threads(int threads) {
#ifdef H2G_HAVE_OPENMP
    return threads > 0 ? threads : omp_get_max_threads();
#else
    (void)threads;
    return 1;
#endif
}

inline double atan2_pos(double y, double x) { return std::atan2(y, x); }

// The float loops over the M leaves in explicit vectors of the register width (simd.h, shared with
// the rasteriser; GCC's vectoriser left the atan2 loop scalar); the arrays are padded to a multiple.
using VF = h2g::simd::Simd<float>::V;
using VI = h2g::simd::Simd<float>::M;
constexpr int FL = h2g::simd::Simd<float>::L;
using h2g::simd::vload;
using h2g::simd::vstore;

// atan2(y, x) for y >= 0, in [0, pi], lane by lane; atan2(0, 0) = 0. tan(pi/8) splits the range:
// above it atan(t) = pi/4 + atan((t - 1) / (t + 1)); atan(t) / t is a polynomial in t^2 on
// [0, tan(pi/8)] (least squares, |error| < 6e-10)
inline VF atan2_pos(VF y, VF x) {
    const VF zero = VF{};
    const VF ax = x < zero ? -x : x;
    const VF hi = y < ax ? ax : y, lo = ax < y ? ax : y;
    VF t = hi > zero ? lo / hi : zero;
    const VI big = t > 0.41421356f;
    t = big ? (t - 1.0f) / (t + 1.0f) : t;
    const VF z = t * t;
    VF p = zero - 0.06118065f;
    p = p * z + 0.10607196f;
    p = p * z - 0.14244835f;
    p = p * z + 0.19998489f;
    p = p * z - 0.33333313f;
    p = p * z + 1.0f;
    VF r = t * p + (big ? zero + 0.78539816f : zero);
    r = y > ax ? 1.57079633f - r : r;
    return x < zero ? 3.14159265f - r : r;
}

// exp(x) for x <= 0 (the softmax terms), lane by lane: 2^k exp(r) with |r| <= ln2/2 and a degree-6
// Taylor polynomial (relative error < 2e-7); 0 below -87
inline VF exp_nonpos(VF x) {
    x = x > -87.0f ? x : VF{} - 87.0f;
    VF k;
    for (int l = 0; l < FL; ++l) k[l] = std::floor(x[l] * 1.44269504f + 0.5f);
    const VF r = (x - k * 0.693145751953125f) - k * 1.428606765330187e-6f;
    VF p = VF{} + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const VI bits = (__builtin_convertvector(k, VI) + 127) << 23;
    return p * (VF)bits;
}

inline double exp_nonpos(double x) { return std::exp(x); }

template <typename T>
double leaf_angle(int64_t B, int64_t M, const double* a, const double* r2, const double* s0, const double* p0,
                  const double* rp, const int64_t* inv, double c, double tau, double rel, bool grad, T* g_a,
                  T* coef, T* g_p0, T* g_rp, int threads) {
    const double sc = std::sqrt(c);
    const int nt = resolve_threads(threads);
    std::vector<double> acc(size_t(nt) * 2 * M, 0.0);  // per-thread g_p0, g_rp
    double total = 0.0;
    const double gscale = -1.0 / (tau * double(B));  // dL/dtheta = (softmax - onehot) * gscale
#ifdef H2G_HAVE_OPENMP
#pragma omp parallel num_threads(nt) reduction(+ : total)
#endif
    {
#ifdef H2G_HAVE_OPENMP
        const int tid = omp_get_thread_num();
#else
        const int tid = 0;
#endif
        const int64_t Mp = (M + FL - 1) / FL * FL;  // padded for the float vectors (lanes >= M stay 0)
        std::vector<T> perp(Mp), radial(Mp), logit(Mp);
        std::vector<T> inv_perp(M), a_over_perp(M);
        std::vector<T> coincident(Mp);  // 1 where the pair coincides, else 0
        double* ap0 = acc.data() + size_t(tid) * 2 * M;
        double* arp = ap0 + M;
#ifdef H2G_HAVE_OPENMP
#pragma omp for schedule(static)
#endif
        for (int64_t b = 0; b < B; ++b) {
            const double* ab = a + b * M;
            const double rb2 = r2[b], s0b = s0[b];
#pragma omp simd
            for (int64_t m = 0; m < M; ++m) {
                const double am = ab[m];
                const double psq_raw = rb2 - am * am;
                const bool free = psq_raw > NORM_SQ_FLOOR;
                const double psq = free ? psq_raw : NORM_SQ_FLOOR;
                const double pd = std::sqrt(psq);
                const double rad = sc * (p0[m] * am - s0b * rp[m]);
                const double dar = am - rp[m];
                const double lim = rel * p0[m];
                coincident[m] = psq + dar * dar <= lim * lim ? T(1) : T(0);
                perp[m] = T(pd);
                radial[m] = T(rad);
                const double ip = free ? 1.0 / pd : 0.0;
                inv_perp[m] = T(ip);
                a_over_perp[m] = T(am * ip);
            }
            T mx = T(-1e30);
            T target, se = 0;
            if constexpr (std::is_same_v<T, float>) {
                VI lane;
                for (int l = 0; l < FL; ++l) lane[l] = l;
                const float scale = float(-1.0 / tau);
                VF vmx = VF{} - 1e30f;
                for (int64_t m0 = 0; m0 < Mp; m0 += FL) {
                    const VI valid = (lane + int32_t(m0)) < int32_t(M);
                    const VF th = atan2_pos(vload(perp.data() + m0), vload(radial.data() + m0));
                    const VF lg = (vload(coincident.data() + m0) != 0.0f ? VF{} : th) * scale;
                    vstore(logit.data() + m0, lg);
                    vmx = valid && lg > vmx ? lg : vmx;
                }
                for (int l = 0; l < FL; ++l) mx = std::max(mx, vmx[l]);
                target = logit[inv[b]];
                VF vse = VF{};
                for (int64_t m0 = 0; m0 < Mp; m0 += FL) {
                    const VI valid = (lane + int32_t(m0)) < int32_t(M);
                    const VF e = valid ? exp_nonpos(vload(logit.data() + m0) - mx) : VF{};
                    vstore(logit.data() + m0, e);  // now exp(logit - max)
                    vse += e;
                }
                for (int l = 0; l < FL; ++l) se += vse[l];
            } else {
                for (int64_t m = 0; m < M; ++m) {
                    const T th = coincident[m] != T(0) ? T(0) : atan2_pos(perp[m], radial[m]);
                    logit[m] = th * T(-1.0 / tau);
                    mx = std::max(mx, logit[m]);
                }
                target = logit[inv[b]];
                for (int64_t m = 0; m < M; ++m) {
                    logit[m] = exp_nonpos(logit[m] - mx);  // now exp(logit - max)
                    se += logit[m];
                }
            }
            const int64_t t = inv[b];
            total += double(mx + std::log(se) - target);
            if (!grad) continue;
            const T inv_se = T(1) / se;
            T cb = 0;
            T* gab = g_a + b * M;
#pragma omp simd reduction(+ : cb)
            for (int64_t m = 0; m < M; ++m) {
                const T G = (logit[m] * inv_se - (m == t ? T(1) : T(0))) * T(gscale);
                const T pm = perp[m], rm = radial[m];
                T den = pm * pm + rm * rm;
                den = den > T(NORM_SQ_FLOOR) ? den : T(NORM_SQ_FLOOR);
                const T Gd = coincident[m] != T(0) ? T(0) : G / den;
                const T GE = Gd * rm;   // dL/dperp
                const T GF = -Gd * pm;  // dL/dradial
                gab[m] = GF * T(sc * p0[m]) - GE * a_over_perp[m];
                cb += GE * inv_perp[m] - GF * T(sc * rp[m] / s0b);
                ap0[m] += double(GF) * sc * ab[m];
                arp[m] -= double(GF) * sc * s0b;
            }
            coef[b] = cb;
        }
    }
    if (grad) {
        for (int64_t m = 0; m < M; ++m) {
            double sp = 0.0, sr = 0.0;
            for (int k = 0; k < nt; ++k) {
                sp += acc[size_t(k) * 2 * M + m];
                sr += acc[size_t(k) * 2 * M + M + m];
            }
            g_p0[m] = T(sp);
            g_rp[m] = T(sr);
        }
    }
    return total / double(B);
}

// One pass over the batch: ss64 = double(ss) [B,D], r = |ss_b| [B] (floored at sqrt(NORM_SQ_FLOOR)),
// V[m] = sum of ss_b over the rays of leaf m [M,D] (float64 sums, in ray order).
template <typename T>
void ray_stats(int64_t B, int64_t D, int64_t M, const T* ss, const int64_t* inv, double* ss64, double* r, double* V) {
    std::fill(V, V + M * D, 0.0);
    const double rmin = std::sqrt(NORM_SQ_FLOOR);
    for (int64_t b = 0; b < B; ++b) {
        const T* x = ss + b * D;
        double* y = ss64 + b * D;
        double* v = V + inv[b] * D;
        double sq = 0.0;
#pragma omp simd reduction(+ : sq)
        for (int64_t j = 0; j < D; ++j) {
            const double e = double(x[j]);
            y[j] = e;
            v[j] += e;
            sq += e * e;
        }
        r[b] = std::max(std::sqrt(sq), rmin);
    }
}

template <typename T>
void scatter_rows(int64_t B, int64_t K, int64_t d, const T* grad_h, const int64_t* local, const T* w, int64_t R,
                  T* out) {
    for (int64_t b = 0; b < B; ++b) {
        const T* g = grad_h + b * d;
        for (int64_t k = 0; k < K; ++k) {
            const int64_t r = local[b * K + k];
            if (r < 0 || r >= R) continue;
            const T wk = w[b * K + k];
            T* o = out + r * d;
#pragma omp simd
            for (int64_t j = 0; j < d; ++j) o[j] += wk * g[j];
        }
    }
}

template <typename T>
void row_adam(int64_t d, T* param, T* exp_avg, T* exp_avg_sq, int64_t* row_steps, int64_t R, const int64_t* rows,
              const T* grad, double lr, double b1, double b2, double eps, double wd, int threads) {
    const int nt = resolve_threads(threads);
#ifdef H2G_HAVE_OPENMP
#pragma omp parallel for num_threads(nt) schedule(static)
#endif
    for (int64_t i = 0; i < R; ++i) {
        const int64_t row = rows[i];
        const int64_t st = ++row_steps[row];
        const T bc1 = T(1) - T(std::pow(b1, double(st)));
        const T bc2_sqrt = std::sqrt(T(1) - T(std::pow(b2, double(st))));
        T* p = param + row * d;
        T* m = exp_avg + row * d;
        T* v = exp_avg_sq + row * d;
        const T* g = grad + i * d;
#pragma omp simd
        for (int64_t j = 0; j < d; ++j) {
            m[j] = m[j] * T(b1) + g[j] * T(1 - b1);
            v[j] = v[j] * T(b2) + g[j] * g[j] * T(1 - b2);
            const T denom = std::sqrt(v[j]) / bc2_sqrt + T(eps);
            const T upd = (m[j] / bc1) / denom + T(wd) * p[j];
            p[j] -= T(lr) * upd;
        }
    }
}

// -- bindings --------------------------------------------------------------------------------------

template <typename T>
using Arr = py::array_t<T, py::array::c_style>;

template <typename A>
void check(const A& a, std::initializer_list<py::ssize_t> shape, const char* name) {
    bool ok = a.ndim() == py::ssize_t(shape.size());
    int k = 0;
    for (py::ssize_t s : shape) {
        if (ok && s >= 0 && a.shape(k) != s) ok = false;
        ++k;
    }
    if (!ok) {
        std::string got = "[";
        for (int i = 0; i < a.ndim(); ++i) got += (i ? ", " : "") + std::to_string(a.shape(i));
        throw std::invalid_argument(std::string("_grouping_core: ") + name + " has the wrong shape " + got + "]");
    }
}

template <typename T>
double leaf_angle_py(const Arr<double>& a, const Arr<double>& r2, const Arr<double>& s0, const Arr<double>& p0,
                     const Arr<double>& rp, const Arr<int64_t>& inv, double c, double tau, double rel, bool grad,
                     Arr<T> g_a, Arr<T> coef, Arr<T> g_p0, Arr<T> g_rp, int threads) {
    const py::ssize_t B = a.shape(0), M = a.ndim() == 2 ? a.shape(1) : -1;
    check(a, {B, M}, "a");
    check(r2, {B}, "r2");
    check(s0, {B}, "s0");
    check(p0, {M}, "p0");
    check(rp, {M}, "rp");
    check(inv, {B}, "inv");
    if (grad) {
        check(g_a, {B, M}, "g_a");
        check(coef, {B}, "coef");
        check(g_p0, {M}, "g_p0");
        check(g_rp, {M}, "g_rp");
    }
    const int64_t* pi = inv.data();
    for (py::ssize_t b = 0; b < B; ++b)
        if (pi[b] < 0 || pi[b] >= M) throw std::invalid_argument("_grouping_core: inv out of range");
    const double* pa = a.data();
    const double *pr2 = r2.data(), *ps0 = s0.data(), *pp0 = p0.data(), *prp = rp.data();
    const int64_t* pinv = inv.data();
    T *ga = grad ? g_a.mutable_data() : nullptr, *cf = grad ? coef.mutable_data() : nullptr;
    T *gp = grad ? g_p0.mutable_data() : nullptr, *gr = grad ? g_rp.mutable_data() : nullptr;
    py::gil_scoped_release release;
    return leaf_angle<T>(B, M, pa, pr2, ps0, pp0, prp, pinv, c, tau, rel, grad, ga, cf, gp, gr, threads);
}

template <typename T>
void ray_stats_py(const Arr<T>& ss, const Arr<int64_t>& inv, Arr<double> ss64, Arr<double> r, Arr<double> V) {
    const py::ssize_t B = ss.shape(0), D = ss.ndim() == 2 ? ss.shape(1) : -1, M = V.shape(0);
    check(ss, {B, D}, "ss");
    check(inv, {B}, "inv");
    check(ss64, {B, D}, "ss64");
    check(r, {B}, "r");
    check(V, {M, D}, "V");
    const int64_t* pi = inv.data();
    for (py::ssize_t b = 0; b < B; ++b)
        if (pi[b] < 0 || pi[b] >= M) throw std::invalid_argument("_grouping_core: inv out of range");
    const T* x = ss.data();
    double *y = ss64.mutable_data(), *pr = r.mutable_data(), *pv = V.mutable_data();
    py::gil_scoped_release release;
    ray_stats<T>(B, D, M, x, pi, y, pr, pv);
}

template <typename T>
void scatter_rows_py(const Arr<T>& grad_h, const Arr<int64_t>& local, const Arr<T>& w, Arr<T> out) {
    const py::ssize_t B = grad_h.shape(0), d = grad_h.ndim() == 2 ? grad_h.shape(1) : -1;
    const py::ssize_t K = local.ndim() == 2 ? local.shape(1) : -1;
    check(grad_h, {B, d}, "grad_h");
    check(local, {B, K}, "local");
    check(w, {B, K}, "w");
    check(out, {-1, d}, "out");
    const T *g = grad_h.data(), *pw = w.data();
    const int64_t* pl = local.data();
    T* po = out.mutable_data();
    const int64_t R = out.shape(0);
    py::gil_scoped_release release;
    scatter_rows<T>(B, K, d, g, pl, pw, R, po);
}

template <typename T>
void row_adam_py(Arr<T> param, Arr<T> exp_avg, Arr<T> exp_avg_sq, Arr<int64_t> row_steps, const Arr<int64_t>& rows,
                 const Arr<T>& grad, double lr, double b1, double b2, double eps, double wd, int threads) {
    const py::ssize_t N = param.shape(0), d = param.ndim() == 2 ? param.shape(1) : -1;
    const py::ssize_t R = rows.shape(0);
    check(param, {N, d}, "param");
    check(exp_avg, {N, d}, "exp_avg");
    check(exp_avg_sq, {N, d}, "exp_avg_sq");
    check(row_steps, {N}, "row_steps");
    check(rows, {R}, "rows");
    check(grad, {R, d}, "grad");
    const int64_t* pr = rows.data();
    for (py::ssize_t i = 0; i < R; ++i)
        if (pr[i] < 0 || pr[i] >= N) throw std::invalid_argument("_grouping_core: row index out of range");
    T *p = param.mutable_data(), *m = exp_avg.mutable_data(), *v = exp_avg_sq.mutable_data();
    int64_t* st = row_steps.mutable_data();
    const T* g = grad.data();
    py::gil_scoped_release release;
    row_adam<T>(d, p, m, v, st, R, pr, g, lr, b1, b2, eps, wd, threads);
}

}  // namespace

PYBIND11_MODULE(_grouping_core, mod) {
    mod.doc() = "Kernels of the grouping stage (see h2g_points/train/csrc/grouping.cpp)";
    // one name per dtype and no silent conversion: an output array converted to a temporary copy
    // would drop the results
    const auto A = [](const char* n) { return py::arg(n).noconvert(); };
    const auto S = [](const char* n) { return py::arg(n); };
    mod.def("leaf_angle_f32", &leaf_angle_py<float>, A("a"), A("r2"), A("s0"), A("p0"), A("rp"), A("inv"), S("c"),
            S("tau"), S("rel"), S("grad"), A("g_a"), A("coef"), A("g_p0"), A("g_rp"), S("threads"));
    mod.def("leaf_angle_f64", &leaf_angle_py<double>, A("a"), A("r2"), A("s0"), A("p0"), A("rp"), A("inv"), S("c"),
            S("tau"), S("rel"), S("grad"), A("g_a"), A("coef"), A("g_p0"), A("g_rp"), S("threads"));
    mod.def("ray_stats_f32", &ray_stats_py<float>, A("ss"), A("inv"), A("ss64"), A("r"), A("V"));
    mod.def("ray_stats_f64", &ray_stats_py<double>, A("ss"), A("inv"), A("ss64"), A("r"), A("V"));
    mod.def("scatter_rows_f32", &scatter_rows_py<float>, A("grad_h"), A("local"), A("w"), A("out"));
    mod.def("scatter_rows_f64", &scatter_rows_py<double>, A("grad_h"), A("local"), A("w"), A("out"));
    mod.def("row_adam_f32", &row_adam_py<float>, A("param"), A("exp_avg"), A("exp_avg_sq"), A("row_steps"),
            A("rows"), A("grad"), S("lr"), S("b1"), S("b2"), S("eps"), S("wd"), S("threads"));
    mod.def("row_adam_f64", &row_adam_py<double>, A("param"), A("exp_avg"), A("exp_avg_sq"), A("row_steps"),
            A("rows"), A("grad"), S("lr"), S("b1"), S("b2"), S("eps"), S("wd"), S("threads"));
}

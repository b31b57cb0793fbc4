// SSIM of the colour stage (stage 1) over raw buffers, forward and backward, with pybind11 bindings
// (numpy in and out, no torch): the module h2g_points.train._colour_core. The specification is the
// pure-torch h2g_points.train.ssim.ssim_torch (separable Gaussian window, zero padding, mean over
// pixels and channels); tests/test_ssim.py compares them and checks the gradient in float64.
//
// Shapes (row-major, contiguous): images x, y [H,W,C] (interleaved channels), window g [k] (odd k).
//
//   ssim_fwd  x, y, g -> mean SSIM (double), and with `grad`: the derivatives of the mean with respect
//             to the five filtered maps, folded into three planar maps [C,H,W]: d/d mu_x, d/d E[x^2]
//             and d/d E[xy] (mu_y, E[y^2] belong to the constant target)
//   ssim_bwd  x, y, g, the three maps, upstream gradient -> dx [H,W,C]
//
// With S = A1 A2 / (B1 B2), A1 = 2 mx my + c1, A2 = 2 sxy + c2, B1 = mx^2 + my^2 + c1,
// B2 = sxx + syy + c2 (sxx = E[x^2] - mx^2, sxy = E[xy] - mx my):
//   dS/dmx = 2 my (A2 - A1) / (B1 B2) - 2 mx S (1/B1 - 1/B2),  dS/dE[x^2] = -S / B2,
//   dS/dE[xy] = 2 A1 / (B1 B2);
// and dx(q) = G^T dmx (q) + 2 x(q) G^T dExx (q) + y(q) G^T dExy (q), G^T being the filter with the
// window reversed (the adjoint of a zero-padded correlation).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#ifdef H2G_HAVE_OPENMP
#include <omp.h>
#endif

namespace py = pybind11;

namespace {

int resolve_threads(int threads) {
#ifdef H2G_HAVE_OPENMP
    return threads > 0 ? threads : omp_get_max_threads();
#else
    (void)threads;
    return 1;
#endif
}

// vectors of the GCC/Clang vector extensions as wide as the build's registers: 64 bytes with AVX-512,
// 32 otherwise (a vector wider than the registers is lowered through the stack, and the filter's
// accumulators no longer stay in registers: 10-20x slower on an AVX2 machine)
#if defined(__AVX512F__)
constexpr int kVecBytes = 64;
#else
constexpr int kVecBytes = 32;
#endif
template <typename T>
struct Vec {
    typedef T V __attribute__((vector_size(kVecBytes)));
    static constexpr int L = kVecBytes / int(sizeof(T));
    static V load(const T* p) {
        V v;
        std::memcpy(&v, p, sizeof(V));
        return v;
    }
    static void store(T* p, V v) { std::memcpy(p, &v, sizeof(V)); }
};

// dst[x] = sum_t g[t] rows[t][x] for x < W, with rows[t] = src + t for a row filtered along x (src
// padded by k - 1) or the window's rows for a filter along y: the sums of NB vectors of columns stay in
// registers over the k taps (independent FMA chains)
template <typename T, int NB, typename Row>
inline int taps_block(int x, int W, int k, const T* __restrict g, Row row, T* __restrict dst) {
    using X = Vec<T>;
    using V = typename X::V;
    constexpr int L = X::L;
    for (; x + NB * L <= W; x += NB * L) {
        V a[NB];
        for (int u = 0; u < NB; ++u) a[u] = g[0] * X::load(row(0) + x + u * L);
        for (int t = 1; t < k; ++t) {
            const T* rt = row(t);
            for (int u = 0; u < NB; ++u) a[u] += g[t] * X::load(rt + x + u * L);
        }
        for (int u = 0; u < NB; ++u) X::store(dst + x + u * L, a[u]);
    }
    return x;
}

template <typename T, typename Row>
inline void taps_any(int W, int k, const T* __restrict g, Row row, T* __restrict dst) {
    int x = taps_block<T, 4>(0, W, k, g, row, dst);
    x = taps_block<T, 1>(x, W, k, g, row, dst);
    for (; x < W; ++x) {
        T acc = g[0] * row(0)[x];
        for (int t = 1; t < k; ++t) acc += g[t] * row(t)[x];
        dst[x] = acc;
    }
}

template <typename T>
inline void taps(int W, int k, const T* __restrict g, const T* __restrict src, T* __restrict dst) {
    taps_any(W, k, g, [src](int t) { return src + t; }, dst);
}

template <typename T>
inline void taps_rows(int W, int k, const T* __restrict g, const T* const* rows, T* __restrict dst) {
    taps_any(W, k, g, [rows](int t) { return rows[t]; }, dst);
}

// Separable filtering of M planar maps, streamed by rows: the rows a band of output rows needs are
// filtered along x into a ring of k rows per map, and each output row is the window's combination of k
// ring rows, handed to `emit(y, rows)` (rows[m] -> W values of map m). `source(y, rows)` writes the M
// unfiltered maps of image row y. Zero padding on both axes; everything stays in the cache.
template <typename T, int M, typename Source, typename Emit>
void filter_rows(int H, int W, const T* g, int k, int y0, int y1, Source&& source, Emit&& emit) {
    const int r = k / 2;
    const size_t wp = size_t(W) + 2 * r;
    std::vector<T> src(M * wp, T(0));          // the padded unfiltered rows
    std::vector<T> ring(static_cast<size_t>(M) * k * W);  // [M][k][W] rows filtered along x, row y at y mod k
    std::vector<T> out(static_cast<size_t>(M) * W);      // one output row per map
    T* srows[M];
    for (int m = 0; m < M; ++m) srows[m] = src.data() + m * wp + r;
    T* orows[M];
    for (int m = 0; m < M; ++m) orows[m] = out.data() + size_t(m) * W;
    for (int yy = y0 - r; yy < y1 + r; ++yy) {
        const int slot = ((yy % k) + k) % k;
        if (yy >= 0 && yy < H) {
            source(yy, srows);
            for (int m = 0; m < M; ++m)
                taps(W, k, g, src.data() + m * wp, ring.data() + (size_t(m) * k + slot) * W);
        } else {
            for (int m = 0; m < M; ++m) std::fill_n(ring.data() + (size_t(m) * k + slot) * W, W, T(0));
        }
        const int y = yy - r;  // the output row whose window is now complete
        if (y < y0) continue;
        const T* rp[32];  // the window's rows in the ring (k <= 31)
        for (int m = 0; m < M; ++m) {
            const T* base = ring.data() + size_t(m) * k * W;
            for (int t = 0; t < k; ++t) rp[t] = base + size_t(((y + t - r) % k + k) % k) * W;
            taps_rows(W, k, g, rp, orows[m]);
        }
        emit(y, orows);
    }
}

// rows of the image split into one band per thread (each band filters r rows of its neighbours again)
template <typename F>
void for_bands(int H, int threads, F&& body) {
    const int bands = std::max(1, std::min(threads, H / 16));
#pragma omp parallel for schedule(static, 1) num_threads(bands)
    for (int b = 0; b < bands; ++b) body(int(int64_t(H) * b / bands), int(int64_t(H) * (b + 1) / bands));
}

template <typename T>
double ssim_fwd(int H, int W, int C, const T* x, const T* y, const T* g, int k, double c1d, double c2d, bool grad,
                T* dmx, T* dexx, T* dexy, int threads) {
    const int64_t P = int64_t(H) * W;
    const T c1 = T(c1d), c2 = T(c2d);
    const double inv_n = 1.0 / double(P * C);
    const T s_n = T(inv_n);
    double total = 0;
    for (int c = 0; c < C; ++c) {
        for_bands(H, threads, [&](int y0, int y1) {
            double part = 0;
            auto source = [&](int row, T** rows) {  // x, y, x^2, y^2, xy of channel c
                const T* xr = x + int64_t(row) * W * C + c;
                const T* yr = y + int64_t(row) * W * C + c;
                for (int i = 0; i < W; ++i) {
                    const T a = xr[int64_t(i) * C], b = yr[int64_t(i) * C];
                    rows[0][i] = a, rows[1][i] = b, rows[2][i] = a * a, rows[3][i] = b * b, rows[4][i] = a * b;
                }
            };
            auto emit = [&](int row, T** mu) {
                const T *__restrict mx = mu[0], *__restrict my = mu[1], *__restrict exx = mu[2];
                const T *__restrict eyy = mu[3], *__restrict exy = mu[4];
                const int64_t o = int64_t(c) * P + int64_t(row) * W;
                T sum = 0;
                for (int i = 0; i < W; ++i) {
                    const T ax = mx[i], ay = my[i];
                    const T sxx = exx[i] - ax * ax, syy = eyy[i] - ay * ay, sxy = exy[i] - ax * ay;
                    const T A1 = 2 * ax * ay + c1, A2 = 2 * sxy + c2;
                    const T B1 = ax * ax + ay * ay + c1, B2 = sxx + syy + c2;
                    const T ib1 = T(1) / B1, ib2 = T(1) / B2;
                    const T S = A1 * A2 * (ib1 * ib2);
                    sum += S;
                    if (grad) {
                        dmx[o + i] = s_n * (2 * ay * (A2 - A1) * (ib1 * ib2) - 2 * ax * S * (ib1 - ib2));
                        dexx[o + i] = s_n * (-S * ib2);
                        dexy[o + i] = s_n * (2 * A1 * (ib1 * ib2));
                    }
                }
                part += double(sum);
            };
            filter_rows<T, 5>(H, W, g, k, y0, y1, source, emit);
#pragma omp atomic
            total += part;
        });
    }
    return total * inv_n;
}

template <typename T>
void ssim_bwd(int H, int W, int C, const T* x, const T* y, const T* g, int k, const T* dmx, const T* dexx,
              const T* dexy, double grad_out, T* dx, int threads) {
    const int64_t P = int64_t(H) * W;
    std::vector<T> gr(g, g + k);
    std::reverse(gr.begin(), gr.end());  // the adjoint filter
    const T go = T(grad_out);
    for (int c = 0; c < C; ++c) {
        for_bands(H, threads, [&](int y0, int y1) {
            auto source = [&](int row, T** rows) {
                const int64_t o = int64_t(c) * P + int64_t(row) * W;
                std::copy_n(dmx + o, W, rows[0]);
                std::copy_n(dexx + o, W, rows[1]);
                std::copy_n(dexy + o, W, rows[2]);
            };
            auto emit = [&](int row, T** b) {
                const T *__restrict b0 = b[0], *__restrict b1 = b[1], *__restrict b2 = b[2];
                const int64_t o = int64_t(row) * W * C + c;
                for (int i = 0; i < W; ++i) {
                    const int64_t q = o + int64_t(i) * C;
                    dx[q] = go * (b0[i] + 2 * x[q] * b1[i] + y[q] * b2[i]);
                }
            };
            filter_rows<T, 3>(H, W, gr.data(), k, y0, y1, source, emit);
        });
    }
}

template <typename A>
void check(const A& a, std::initializer_list<py::ssize_t> shape, const char* name) {
    bool ok = a.ndim() == py::ssize_t(shape.size());
    int d = 0;
    for (py::ssize_t s : shape) {
        if (ok && s >= 0 && a.shape(d) != s) ok = false;
        ++d;
    }
    if (!ok) throw std::invalid_argument(std::string("_colour_core: ") + name + " has the wrong shape");
}

template <typename T>
using Arr = py::array_t<T, py::array::c_style>;

template <typename T>
double ssim_fwd_py(const Arr<T>& x, const Arr<T>& y, const Arr<T>& g, double c1, double c2, bool grad, Arr<T>& dmx,
                   Arr<T>& dexx, Arr<T>& dexy, int threads) {
    check(x, {-1, -1, -1}, "x [H,W,C]");
    const int H = int(x.shape(0)), W = int(x.shape(1)), C = int(x.shape(2));
    check(y, {H, W, C}, "y [H,W,C]");
    check(g, {-1}, "window [k]");
    const int k = int(g.shape(0));
    if (k % 2 != 1 || k > 31) throw std::invalid_argument("_colour_core: the window must have an odd length <= 31");
    if (grad) {
        check(dmx, {C, H, W}, "dmx [C,H,W]");
        check(dexx, {C, H, W}, "dexx [C,H,W]");
        check(dexy, {C, H, W}, "dexy [C,H,W]");
    }
    py::gil_scoped_release nogil;
    return ssim_fwd<T>(H, W, C, x.data(), y.data(), g.data(), k, c1, c2, grad,
                       grad ? dmx.mutable_data() : nullptr, grad ? dexx.mutable_data() : nullptr,
                       grad ? dexy.mutable_data() : nullptr, resolve_threads(threads));
}

template <typename T>
void ssim_bwd_py(const Arr<T>& x, const Arr<T>& y, const Arr<T>& g, const Arr<T>& dmx, const Arr<T>& dexx,
                 const Arr<T>& dexy, double grad_out, Arr<T>& dx, int threads) {
    check(x, {-1, -1, -1}, "x [H,W,C]");
    const int H = int(x.shape(0)), W = int(x.shape(1)), C = int(x.shape(2));
    check(y, {H, W, C}, "y [H,W,C]");
    check(g, {-1}, "window [k]");
    if (g.shape(0) % 2 != 1 || g.shape(0) > 31) throw std::invalid_argument("_colour_core: the window must have an odd length <= 31");
    check(dmx, {C, H, W}, "dmx [C,H,W]");
    check(dexx, {C, H, W}, "dexx [C,H,W]");
    check(dexy, {C, H, W}, "dexy [C,H,W]");
    check(dx, {H, W, C}, "dx [H,W,C]");
    py::gil_scoped_release nogil;
    ssim_bwd<T>(H, W, C, x.data(), y.data(), g.data(), int(g.shape(0)), dmx.data(), dexx.data(), dexy.data(),
                grad_out, dx.mutable_data(), resolve_threads(threads));
}

template <typename T>
void define(py::module_& m, const char* sfx) {
    m.def((std::string("ssim_fwd_") + sfx).c_str(), &ssim_fwd_py<T>, py::arg("x").noconvert(),
          py::arg("y").noconvert(), py::arg("window").noconvert(), py::arg("c1"), py::arg("c2"), py::arg("grad"),
          py::arg("dmx").noconvert(), py::arg("dexx").noconvert(), py::arg("dexy").noconvert(), py::arg("threads"),
          "mean SSIM of x, y [H,W,C]; with grad, writes the derivative maps [C,H,W]");
    m.def((std::string("ssim_bwd_") + sfx).c_str(), &ssim_bwd_py<T>, py::arg("x").noconvert(),
          py::arg("y").noconvert(), py::arg("window").noconvert(), py::arg("dmx").noconvert(),
          py::arg("dexx").noconvert(), py::arg("dexy").noconvert(), py::arg("grad_out"), py::arg("dx").noconvert(),
          py::arg("threads"), "dx [H,W,C] of the mean SSIM times grad_out");
}

}  // namespace

PYBIND11_MODULE(_colour_core, mod) {
    mod.doc() = "h2g_points colour-stage kernels: SSIM forward and backward (raw buffers, OpenMP, no torch)";
    define<float>(mod, "f32");
    define<double>(mod, "f64");
}

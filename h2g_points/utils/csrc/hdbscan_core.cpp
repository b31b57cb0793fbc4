// HDBSCAN's dense ("generic") single-linkage tree from a Gram matrix, bit for bit as hdbscan builds
// it, with pybind11 bindings (numpy in and out). The specification is the numpy path of
// h2g_points/utils/hdbscan_tree.py (itself checked against hdbscan.HDBSCAN(algorithm="generic"));
// tests/test_eval_fast_paths.py compares all three.
//
//   mst(g [n,n] f64, sq [n] f64, k, portable=False, upper_only=False) -> [n-1, 3] f64 (source, new node, distance), hdbscan's
//       mst_linkage_core on the mutual-reachability matrix, which is never formed: with
//       d2[i,j] = ((-2 g[i,j]) + sq[i]) + sq[j] (sklearn's euclidean_distances: g = X X^T from BLAS,
//       sq the squared row norms), the squared core distance c2[j] is the k-th smallest of column j
//       of d2 (the diagonal counting as 0 and smallest), clipped at 0, and the mutual reachability
//       max(sqrt(max(d2, 0)), sqrt(c2[i]), sqrt(c2[j])) = sqrt(max(d2[i,j], c2[i], c2[j])) (sqrt is
//       monotone and correctly rounded). g is symmetric (syrk), so column j of d2 is row j of
//       ((-2 g) + sq[i]) + sq[j] with the additions in the other order; each is computed as written,
//       so no rounding differs from numpy's. Prim's loop is hdbscan's: first minimum on ties; with
//       AVX-512 it is one fused pass per row that takes square roots only where a key may fall
//       (prim_avx512). portable=True runs the first implementation (core_distances_select, then
//       prim_scalar), which the tests compare with the default bit for bit.
//       upper_only=True: only the upper triangle of g is set (cblas_dsyrk's output); the lower one is
//       filled in place (the same copies numpy's matmul makes) just before core_distances reads it.
//   core_distances2(g, sq, k, portable=False) -> [n] f64, the squared core distances c2 alone.
//   fill_lower(g [n,n] f64): the upper triangle copied into the lower one, in place (numpy's matmul
//       does this after its syrk; hdbscan_tree.gram calls the same syrk, then this).
//   label(sorted_mst [n-1, 3] f64) -> [n-1, 4] f64, hdbscan's label (union-find relabelling).
//   submatrix(g [n,n] f64, pos [m] i64, out=None) -> [m, m] f64, g[pos][:, pos] (numpy's np.ix_ gather,
//       faster; into out where given).
//   condense_tree(slt [n-1, 4] f64, min_cluster_size) -> (parent, child, lambda_val, child_size),
//       the columns of hdbscan's condense_tree, row for row.
//
// Built with -ffp-contract=off (no fused multiply-adds that numpy would not do). The GIL is released.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <vector>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

namespace py = pybind11;

namespace {

// The k-th smallest (1-based) of the n - 1 off-diagonal values of row j of d2 (the diagonal, the
// smallest value, is index 0 of numpy's partition, so this is its index k). Only the value is used,
// and the k-th smallest of a multiset does not depend on the order in which it is read, so any exact
// selection gives the same bits. Here: a max-heap of the k smallest values read so far, fed first
// with a window of 2 w + 1 indices around j (the samples are in pixel order, so near indices are
// often near in feature space, and the heap's top, the k-th smallest of the window, is soon a tight
// bound), then with the rest of the row, of which only the few values under the current top are
// inserted (four or eight at a time compared with AVX2; most blocks hold none). The top at the end
// is the k-th smallest of the row. (The first versions took nth_element over the window, then over
// the values not above its bound; on long rows its mispredicted branches cost more than the heap's
// inserts. Rows no longer than the window still take one nth_element, cheaper there.)
inline double d2_col(const double* gj, const double* sq, double sj, int64_t i) {
    double t = -2.0 * gj[i];
    t = t + sq[i];
    return t + sj;  // d2[i, j] = ((-2 g[i,j]) + sq[i]) + sq[j], g[i,j] == g[j,i]
}

// A max-heap of k values (h[0] the largest): replace the top with v (v < h[0]) and restore the heap.
inline void heap_replace_top(double* h, int64_t k, double v) {
    int64_t i = 0;
    for (;;) {
        int64_t c = 2 * i + 1;
        if (c >= k) break;
        if (c + 1 < k && h[c + 1] > h[c]) ++c;
        if (!(h[c] > v)) break;
        h[i] = h[c];
        i = c;
    }
    h[i] = v;
}

// The values d2[i, j] of row j for i in [a, b) (j not among them) into the heap h of k values.
inline void heap_feed(const double* gj, const double* sq, double sj, int64_t a, int64_t b, double* h, int64_t k) {
    int64_t i = a;
#if defined(__AVX2__)
    const __m256d m2 = _mm256_set1_pd(-2.0), vs = _mm256_set1_pd(sj);
    __m256d top = _mm256_set1_pd(h[0]);
    for (; i + 8 <= b; i += 8) {  // the same operations as d2_col, so the same bits
        __m256d t0 = _mm256_mul_pd(m2, _mm256_loadu_pd(gj + i));
        __m256d t1 = _mm256_mul_pd(m2, _mm256_loadu_pd(gj + i + 4));
        t0 = _mm256_add_pd(_mm256_add_pd(t0, _mm256_loadu_pd(sq + i)), vs);
        t1 = _mm256_add_pd(_mm256_add_pd(t1, _mm256_loadu_pd(sq + i + 4)), vs);
        unsigned m = (unsigned)_mm256_movemask_pd(_mm256_cmp_pd(t0, top, _CMP_LT_OQ)) |
                     ((unsigned)_mm256_movemask_pd(_mm256_cmp_pd(t1, top, _CMP_LT_OQ)) << 4);
        if (m) {
            alignas(32) double buf[8];
            _mm256_store_pd(buf, t0);
            _mm256_store_pd(buf + 4, t1);
            while (m) {
                const double v = buf[__builtin_ctz(m)];
                if (v < h[0]) heap_replace_top(h, k, v);
                m &= m - 1;
            }
            top = _mm256_set1_pd(h[0]);
        }
    }
#endif
    for (; i < b; ++i) {
        const double v = d2_col(gj, sq, sj, i);
        if (v < h[0]) heap_replace_top(h, k, v);
    }
}

// Rows [j0, j1) of the lower triangle from the upper one: g[j, i] = g[i, j] for i < j (plain copies).
// Read as column strips of the upper rows, written into rows that the caller reads next, one
// 32 x 32 tile at a time (a tile of the source and one of the destination stay in L1; copying a
// whole strip of rows at once missed the cache at every store).
void fill_lower_rows(double* g, int64_t n, int64_t j0, int64_t j1) {
    constexpr int64_t T = 32;
    for (int64_t i0 = 0; i0 < j1; i0 += T) {
        const int64_t i1 = std::min(i0 + T, j1);
        for (int64_t j = j0; j < j1; ++j) {
            double* dst = g + j * n;
            const int64_t ie = std::min(i1, j);  // i < j
            for (int64_t i = i0; i < ie; ++i) dst[i] = g[i * n + j];
        }
    }
}

// upper_only: only the upper triangle of g holds the Gram matrix (cblas_dsyrk's output); the lower
// triangle is filled here, 32 rows at a time just before they are read (then Prim's loop reads the
// whole matrix), instead of a separate pass over the matrix.
void core_distances(double* g, const double* sq, int64_t n, int64_t k, double* c2, bool upper_only = false) {
    constexpr double INF = std::numeric_limits<double>::infinity();
    const int64_t w = std::max<int64_t>(4 * k, 64);  // the window around j
    std::vector<double> heap(k), row(n <= 2 * w + 1 ? n : 0);
    double* h = heap.data();
    for (int64_t j = 0; j < n; ++j) {
        if (upper_only && j % 32 == 0) fill_lower_rows(g, n, j, std::min<int64_t>(n, j + 32));
        const double* gj = g + j * n;
        const double sj = sq[j];
        const int64_t lo = std::max<int64_t>(0, std::min<int64_t>(j - w, n - (2 * w + 1)));
        const int64_t hi = std::min<int64_t>(n, lo + 2 * w + 1);  // [lo, hi) holds j and >= k + 1 values
        if (hi - lo == n) {  // a short row (the window is all of it): one nth_element is cheaper
            for (int64_t i = 0; i < n; ++i) row[i] = d2_col(gj, sq, sj, i);  // vectorises
            row[j] = INF;  // k <= n - 1 finite values remain
            std::nth_element(row.begin(), row.begin() + (k - 1), row.end());
            const double kth = row[k - 1];
            c2[j] = kth > 0.0 ? kth : 0.0;
            continue;
        }
        // the first k values of the window (j skipped) make the heap, then the rest of it, then the row
        int64_t i = lo, m = 0;
        for (; m < k; ++i)
            if (i != j) h[m++] = d2_col(gj, sq, sj, i);
        std::make_heap(h, h + k);
        if (i <= j) {
            heap_feed(gj, sq, sj, i, j, h, k);
            heap_feed(gj, sq, sj, j + 1, hi, h, k);
        } else {
            heap_feed(gj, sq, sj, i, hi, h, k);
        }
        heap_feed(gj, sq, sj, 0, lo, h, k);
        heap_feed(gj, sq, sj, hi, n, h, k);
        const double kth = h[0];
        c2[j] = kth > 0.0 ? kth : 0.0;  // np.maximum(d2, 0) before the order statistic
    }
}

// The first implementation of core_distances (nth_element over a bounded gather), kept as the check
// of the one above (tests/test_eval_fast_paths.py compares them).
void core_distances_select(const double* g, const double* sq, int64_t n, int64_t k, double* c2) {
    constexpr double INF = std::numeric_limits<double>::infinity();
    const int64_t m = std::min<int64_t>(n, std::max<int64_t>(8 * k, 256));
    std::vector<double> row(n), head(m), keep(n);
    for (int64_t j = 0; j < n; ++j) {
        const double* gj = g + j * n;
        const double sj = sq[j];
        for (int64_t i = 0; i < n; ++i) row[i] = d2_col(gj, sq, sj, i);
        row[j] = INF;  // k <= n - 1 finite values remain
        double kth;
        if (m == n) {
            std::nth_element(row.begin(), row.begin() + (k - 1), row.end());
            kth = row[k - 1];
        } else {
            std::copy(row.begin(), row.begin() + m, head.begin());
            std::nth_element(head.begin(), head.begin() + (k - 1), head.end());
            const double bound = head[k - 1];  // >= the k-th smallest of the whole row
            int64_t c = 0;
            for (int64_t i = 0; i < n; ++i) {  // branch-free gather of the values <= bound
                keep[c] = row[i];
                c += row[i] <= bound;
            }
            std::nth_element(keep.begin(), keep.begin() + (k - 1), keep.begin() + c);
            kth = keep[k - 1];
        }
        c2[j] = kth > 0.0 ? kth : 0.0;  // np.maximum(d2, 0) before the order statistic
    }
}

// hdbscan's mst_linkage_core on the mutual reachability sqrt(max(d2[i,j], c2[i], c2[j])), one row at
// a time. Nodes in the tree keep an infinite key, so that the update and the search need no test;
// the search takes the first minimum, as hdbscan's strict '<' does.
void prim_scalar(const double* g, const double* sq, const double* c2, int64_t n, double* out) {
    constexpr double INF = std::numeric_limits<double>::infinity();
    std::vector<double> cur(n, DBL_MAX), dist(n);
    std::vector<int64_t> src(n, 0);
    int64_t node = 0;
    for (int64_t it = 1; it < n; ++it) {
        cur[node] = INF;  // in the tree
        const double* gu = g + node * n;
        const double su = sq[node], cu = c2[node];
        for (int64_t j = 0; j < n; ++j) {  // row `node` of the mutual reachability (vectorises)
            double t = -2.0 * gu[j];
            t = t + su;
            t = t + sq[j];  // d2[node, j]
            t = t > c2[j] ? t : c2[j];
            t = t > cu ? t : cu;
            dist[j] = std::sqrt(t);
        }
        for (int64_t j = 0; j < n; ++j) {  // in-tree keys are infinite: never lowered
            const bool lower = dist[j] < cur[j] && cur[j] != INF;
            cur[j] = lower ? dist[j] : cur[j];
            src[j] = lower ? node : src[j];
        }
        double best = DBL_MAX;
        int64_t best_node = 0;
        for (int64_t j = 0; j < n; ++j) {
            if (cur[j] < best) {
                best = cur[j];
                best_node = j;
            }
        }
        out[3 * (it - 1) + 0] = (double)src[best_node];
        out[3 * (it - 1) + 1] = (double)best_node;
        out[3 * (it - 1) + 2] = best;
        node = best_node;
    }
}

#if defined(__AVX512F__)
// The same loop in one fused pass per row with AVX-512, the same bits. Each key cur[j] (a distance,
// as hdbscan keeps it) has beside it the squared value curT[j] it is the square root of (+inf while
// cur[j] is DBL_MAX, -inf in the tree). sqrt is monotone and correctly rounded, so t >= curT[j]
// implies sqrt(t) >= cur[j]: only where t < curT[j] is the square root taken and compared with
// cur[j] exactly as hdbscan compares (strict '<'), so the keys and sources are hdbscan's. The first
// minimum of the keys: each lane keeps its first strict minimum, then the smallest index among the
// lanes that hold the overall minimum. Arrays are padded to a multiple of 8 with keys that never win.
void prim_avx512(const double* g, const double* sq_in, const double* c2_in, int64_t n, double* out) {
    constexpr double INF = std::numeric_limits<double>::infinity();
    const int64_t np = (n + 7) & ~int64_t(7);
    std::vector<double> cur(np, INF), curT(np, -INF), sq(np, 0.0), c2(np, 0.0);
    std::vector<int64_t> src(np, 0);
    std::fill(cur.begin(), cur.begin() + n, DBL_MAX);
    std::fill(curT.begin(), curT.begin() + n, INF);
    std::copy(sq_in, sq_in + n, sq.begin());
    std::copy(c2_in, c2_in + n, c2.begin());
    const int64_t nfull = n & ~int64_t(7);
    const __mmask8 tail = (__mmask8)((1u << (n - nfull)) - 1u);
    const __m512d m2 = _mm512_set1_pd(-2.0);
    const __m512i step = _mm512_set1_epi64(8);
    const __m512i lane = _mm512_set_epi64(7, 6, 5, 4, 3, 2, 1, 0);
    int64_t node = 0;
    for (int64_t it = 1; it < n; ++it) {
        cur[node] = INF;  // in the tree
        curT[node] = -INF;
        const double* gu = g + node * n;
        const __m512d su = _mm512_set1_pd(sq[node]), cu = _mm512_set1_pd(c2[node]);
        const __m512i vnode = _mm512_set1_epi64(node);
        __m512d bestv = _mm512_set1_pd(DBL_MAX);
        __m512i besti = _mm512_setzero_si512();
        __m512i idx = lane;
        for (int64_t j0 = 0; j0 < np; j0 += 8) {
            const __m512d gv = j0 < nfull ? _mm512_loadu_pd(gu + j0) : _mm512_maskz_loadu_pd(tail, gu + j0);
            __m512d t = _mm512_mul_pd(m2, gv);
            t = _mm512_add_pd(t, su);
            t = _mm512_add_pd(t, _mm512_loadu_pd(sq.data() + j0));  // d2[node, j]
            t = _mm512_max_pd(t, _mm512_loadu_pd(c2.data() + j0));   // t > c2 ? t : c2 (second on ties)
            t = _mm512_max_pd(t, cu);
            __m512d c = _mm512_loadu_pd(cur.data() + j0);
            const __m512d ct = _mm512_loadu_pd(curT.data() + j0);
            const __mmask8 maybe = _mm512_cmp_pd_mask(t, ct, _CMP_LT_OQ);
            if (maybe) {
                const __m512d d = _mm512_sqrt_pd(t);
                const __mmask8 lower = maybe & _mm512_cmp_pd_mask(d, c, _CMP_LT_OQ);
                c = _mm512_mask_blend_pd(lower, c, d);
                _mm512_storeu_pd(cur.data() + j0, c);
                _mm512_storeu_pd(curT.data() + j0, _mm512_mask_blend_pd(lower, ct, t));
                _mm512_mask_storeu_epi64(src.data() + j0, lower, vnode);
            }
            const __mmask8 lt = _mm512_cmp_pd_mask(c, bestv, _CMP_LT_OQ);
            bestv = _mm512_mask_blend_pd(lt, bestv, c);
            besti = _mm512_mask_blend_epi64(lt, besti, idx);
            idx = _mm512_add_epi64(idx, step);
        }
        const double best = _mm512_reduce_min_pd(bestv);
        int64_t best_node = 0;
        if (best < DBL_MAX) {
            const __mmask8 at = _mm512_cmp_pd_mask(bestv, _mm512_set1_pd(best), _CMP_EQ_OQ);
            best_node = _mm512_mask_reduce_min_epi64(at, besti);
        }
        out[3 * (it - 1) + 0] = (double)src[best_node];
        out[3 * (it - 1) + 1] = (double)best_node;
        out[3 * (it - 1) + 2] = best;
        node = best_node;
    }
}
#endif

#if defined(__AVX2__) && !defined(__AVX512F__)
// prim_avx512 with 4-wide AVX2 vectors (the same keys, sources and first minima; see there).
void prim_avx2(const double* g, const double* sq_in, const double* c2_in, int64_t n, double* out) {
    constexpr double INF = std::numeric_limits<double>::infinity();
    const int64_t np = (n + 3) & ~int64_t(3);
    std::vector<double> cur(np, INF), curT(np, -INF), sq(np, 0.0), c2(np, 0.0);
    std::vector<int64_t> src(np, 0);
    std::fill(cur.begin(), cur.begin() + n, DBL_MAX);
    std::fill(curT.begin(), curT.begin() + n, INF);
    std::copy(sq_in, sq_in + n, sq.begin());
    std::copy(c2_in, c2_in + n, c2.begin());
    const int64_t nfull = n & ~int64_t(3);
    const int64_t rem = n - nfull;
    const __m256i tail = _mm256_set_epi64x(rem > 3 ? -1 : 0, rem > 2 ? -1 : 0, rem > 1 ? -1 : 0, rem > 0 ? -1 : 0);
    const __m256d m2 = _mm256_set1_pd(-2.0);
    const __m256d step = _mm256_set1_pd(4.0);
    int64_t node = 0;
    for (int64_t it = 1; it < n; ++it) {
        cur[node] = INF;  // in the tree
        curT[node] = -INF;
        const double* gu = g + node * n;
        const __m256d su = _mm256_set1_pd(sq[node]), cu = _mm256_set1_pd(c2[node]);
        const __m256i vnode = _mm256_set1_epi64x(node);
        __m256d bestv = _mm256_set1_pd(DBL_MAX);
        __m256d besti = _mm256_setzero_pd();  // indices as doubles (exact below 2^53)
        __m256d idx = _mm256_set_pd(3.0, 2.0, 1.0, 0.0);
        for (int64_t j0 = 0; j0 < np; j0 += 4) {
            const __m256d gv = j0 < nfull ? _mm256_loadu_pd(gu + j0) : _mm256_maskload_pd(gu + j0, tail);
            __m256d t = _mm256_mul_pd(m2, gv);
            t = _mm256_add_pd(t, su);
            t = _mm256_add_pd(t, _mm256_loadu_pd(sq.data() + j0));  // d2[node, j]
            t = _mm256_max_pd(t, _mm256_loadu_pd(c2.data() + j0));   // t > c2 ? t : c2
            t = _mm256_max_pd(t, cu);
            __m256d c = _mm256_loadu_pd(cur.data() + j0);
            const __m256d ct = _mm256_loadu_pd(curT.data() + j0);
            const __m256d maybe = _mm256_cmp_pd(t, ct, _CMP_LT_OQ);
            if (_mm256_movemask_pd(maybe)) {
                const __m256d d = _mm256_sqrt_pd(t);
                const __m256d lower = _mm256_and_pd(maybe, _mm256_cmp_pd(d, c, _CMP_LT_OQ));
                c = _mm256_blendv_pd(c, d, lower);
                _mm256_storeu_pd(cur.data() + j0, c);
                _mm256_storeu_pd(curT.data() + j0, _mm256_blendv_pd(ct, t, lower));
                _mm256_maskstore_epi64(reinterpret_cast<long long*>(src.data() + j0), _mm256_castpd_si256(lower), vnode);
            }
            const __m256d lt = _mm256_cmp_pd(c, bestv, _CMP_LT_OQ);
            bestv = _mm256_blendv_pd(bestv, c, lt);
            besti = _mm256_blendv_pd(besti, idx, lt);
            idx = _mm256_add_pd(idx, step);
        }
        alignas(32) double bv[4], bi[4];
        _mm256_store_pd(bv, bestv);
        _mm256_store_pd(bi, besti);
        double best = bv[0];
        for (int l = 1; l < 4; ++l) best = bv[l] < best ? bv[l] : best;
        int64_t best_node = 0;
        if (best < DBL_MAX) {  // the smallest index among the lanes that hold the minimum
            best_node = std::numeric_limits<int64_t>::max();
            for (int l = 0; l < 4; ++l)
                if (bv[l] == best) best_node = std::min<int64_t>(best_node, (int64_t)bi[l]);
        }
        out[3 * (it - 1) + 0] = (double)src[best_node];
        out[3 * (it - 1) + 1] = (double)best_node;
        out[3 * (it - 1) + 2] = best;
        node = best_node;
    }
}
#endif

void prim(const double* g, const double* sq, const double* c2, int64_t n, double* out, bool portable) {
#if defined(__AVX512F__)
    if (!portable) return prim_avx512(g, sq, c2, n, out);
#elif defined(__AVX2__)
    if (!portable) return prim_avx2(g, sq, c2, n, out);
#endif
    (void)portable;
    prim_scalar(g, sq, c2, n, out);
}

void label(const double* L, int64_t m, double* out) {
    const int64_t n = m + 1;
    std::vector<int64_t> parent(2 * n - 1, -1), size(2 * n - 1, 0);
    std::fill(size.begin(), size.begin() + n, 1);
    int64_t next = n;
    auto find = [&](int64_t x) {
        int64_t r = x;
        while (parent[r] != -1) r = parent[r];
        while (x != r && parent[x] != r) {  // path compression (the root does not depend on it)
            const int64_t p = parent[x];
            parent[x] = r;
            x = p;
        }
        return r;
    };
    for (int64_t e = 0; e < m; ++e) {
        const int64_t a = (int64_t)L[3 * e], b = (int64_t)L[3 * e + 1];
        const int64_t aa = find(a), bb = find(b);
        out[4 * e + 0] = (double)aa;
        out[4 * e + 1] = (double)bb;
        out[4 * e + 2] = L[3 * e + 2];
        out[4 * e + 3] = (double)(size[aa] + size[bb]);
        size[next] = size[aa] + size[bb];
        parent[aa] = next;
        parent[bb] = next;
        ++next;
    }
}

// hdbscan's condense_tree (_hdbscan_tree.pyx): the same breadth-first order over the same tree, so
// the same rows in the same order and the same new cluster labels.
struct Condensed {
    std::vector<int64_t> parent, child, size;
    std::vector<double> lambda;
};

void bfs(const double* h, int64_t num_points, int64_t root, std::vector<int64_t>& out) {
    out.clear();
    out.push_back(root);
    for (size_t q = 0; q < out.size(); ++q) {  // FIFO: level by level, left before right
        const int64_t x = out[q];
        if (x >= num_points) {
            out.push_back((int64_t)h[4 * (x - num_points)]);
            out.push_back((int64_t)h[4 * (x - num_points) + 1]);
        }
    }
}

void condense(const double* h, int64_t m, int64_t min_cluster_size, Condensed& c) {
    const int64_t root = 2 * m, num_points = m + 1;
    int64_t next_label = num_points + 1;
    std::vector<int64_t> nodes, sub;
    bfs(h, num_points, root, nodes);
    std::vector<int64_t> relabel(root + 1, 0);
    relabel[root] = num_points;
    std::vector<int8_t> ignore(nodes.size(), 0);
    auto emit = [&](int64_t p, int64_t ch, double lam, int64_t sz) {
        c.parent.push_back(p);
        c.child.push_back(ch);
        c.lambda.push_back(lam);
        c.size.push_back(sz);
    };
    auto count = [&](int64_t x) { return x >= num_points ? (int64_t)h[4 * (x - num_points) + 3] : (int64_t)1; };
    auto drop = [&](int64_t from, int64_t node, double lam) {  // the points of a runt leave at lam
        bfs(h, num_points, from, sub);
        for (int64_t s : sub) {
            if (s < num_points) emit(relabel[node], s, lam, 1);
            ignore[s] = 1;
        }
    };
    for (int64_t node : nodes) {
        if (ignore[node] || node < num_points) continue;
        const double* row = h + 4 * (node - num_points);
        const int64_t left = (int64_t)row[0], right = (int64_t)row[1];
        const double lam = row[2] > 0.0 ? 1.0 / row[2] : std::numeric_limits<double>::infinity();
        const int64_t lc = count(left), rc = count(right);
        if (lc >= min_cluster_size && rc >= min_cluster_size) {
            relabel[left] = next_label++;
            emit(relabel[node], relabel[left], lam, lc);
            relabel[right] = next_label++;
            emit(relabel[node], relabel[right], lam, rc);
        } else if (lc < min_cluster_size && rc < min_cluster_size) {
            drop(left, node, lam);
            drop(right, node, lam);
        } else if (lc < min_cluster_size) {
            relabel[right] = relabel[node];
            drop(left, node, lam);
        } else {
            relabel[left] = relabel[node];
            drop(right, node, lam);
        }
    }
}

using F64 = py::array_t<double, py::array::c_style>;

py::array_t<double> mst_py(F64 g, const F64& sq, int64_t k, bool portable, bool upper_only) {
    if (g.ndim() != 2 || g.shape(0) != g.shape(1)) throw std::invalid_argument("_hdbscan_core.mst: g must be [n, n]");
    const int64_t n = g.shape(0);
    if (sq.ndim() != 1 || sq.shape(0) != n) throw std::invalid_argument("_hdbscan_core.mst: sq must be [n]");
    if (n < 2 || k < 1 || k > n - 1) throw std::invalid_argument("_hdbscan_core.mst: expected n >= 2, 1 <= k <= n - 1");
    py::array_t<double> out({n - 1, (int64_t)3});
    if (upper_only && !g.writeable()) throw std::invalid_argument("_hdbscan_core.mst: upper_only needs a writeable g");
    double* pg = upper_only ? g.mutable_data() : const_cast<double*>(g.data());  // written only if upper_only
    const double* ps = sq.data();
    double* po = out.mutable_data();
    {
        py::gil_scoped_release release;
        std::vector<double> c2(n);
        if (portable) {
            if (upper_only) fill_lower_rows(pg, n, 0, n);
            core_distances_select(pg, ps, n, k, c2.data());
        } else {
            core_distances(pg, ps, n, k, c2.data(), upper_only);
        }
        prim(pg, ps, c2.data(), n, po, portable);
    }
    return out;
}

py::array_t<double> core2_py(const F64& g, const F64& sq, int64_t k, bool portable) {
    if (g.ndim() != 2 || g.shape(0) != g.shape(1)) throw std::invalid_argument("_hdbscan_core.core_distances2: g must be [n, n]");
    const int64_t n = g.shape(0);
    if (sq.ndim() != 1 || sq.shape(0) != n) throw std::invalid_argument("_hdbscan_core.core_distances2: sq must be [n]");
    if (n < 2 || k < 1 || k > n - 1) throw std::invalid_argument("_hdbscan_core.core_distances2: expected n >= 2, 1 <= k <= n - 1");
    py::array_t<double> out(n);
    const double *pg = g.data(), *ps = sq.data();
    double* po = out.mutable_data();
    {
        py::gil_scoped_release release;
        if (portable)
            core_distances_select(pg, ps, n, k, po);
        else
            core_distances(const_cast<double*>(pg), ps, n, k, po);  // not written (upper_only is false)
    }
    return out;
}

// Copy the upper triangle of g [n, n] into its lower triangle (what numpy's matmul does after its
// syrk, as plain copies, so the same bits), in 64 x 64 tiles rather than numpy's column-strided loop.
void fill_lower_py(py::array_t<double, py::array::c_style> g) {
    if (g.ndim() != 2 || g.shape(0) != g.shape(1)) throw std::invalid_argument("_hdbscan_core.fill_lower: g must be [n, n]");
    const int64_t n = g.shape(0);
    double* p = g.mutable_data();
    py::gil_scoped_release release;
    constexpr int64_t B = 64;
    for (int64_t i0 = 0; i0 < n; i0 += B) {
        const int64_t i1 = std::min(n, i0 + B);
        for (int64_t j0 = i0; j0 < n; j0 += B) {  // tile rows i0..i1 of the upper part, cols j0..j1
            const int64_t j1 = std::min(n, j0 + B);
            for (int64_t i = i0; i < i1; ++i)
                for (int64_t j = std::max(j0, i + 1); j < j1; ++j) p[j * n + i] = p[i * n + j];
        }
    }
}

// g[pos][:, pos] for g [n, n] and int64 positions pos [m] (each in [0, n)): a new [m, m] array.
// out: None, or a C-contiguous float64 [m, m] array to write (and return) instead of a new one.
py::array_t<double> submatrix_py(const F64& g, const py::array_t<int64_t, py::array::c_style>& pos, py::object out_obj) {
    if (g.ndim() != 2 || g.shape(0) != g.shape(1)) throw std::invalid_argument("_hdbscan_core.submatrix: g must be [n, n]");
    if (pos.ndim() != 1) throw std::invalid_argument("_hdbscan_core.submatrix: pos must be [m]");
    const int64_t n = g.shape(0), m = pos.shape(0);
    const int64_t* pp = pos.data();
    for (int64_t a = 0; a < m; ++a)
        if (pp[a] < 0 || pp[a] >= n) throw std::invalid_argument("_hdbscan_core.submatrix: position out of range");
    py::array_t<double, py::array::c_style> out;
    if (out_obj.is_none()) {
        out = py::array_t<double, py::array::c_style>({m, m});
    } else {
        if (!py::isinstance<py::array_t<double, py::array::c_style>>(out_obj))
            throw std::invalid_argument("_hdbscan_core.submatrix: out must be a C-contiguous float64 array");
        out = out_obj.cast<py::array_t<double, py::array::c_style>>();
        if (out.ndim() != 2 || out.shape(0) != m || out.shape(1) != m || !out.writeable())
            throw std::invalid_argument("_hdbscan_core.submatrix: out must be a writeable [m, m] array");
        if (out.data() == g.data()) throw std::invalid_argument("_hdbscan_core.submatrix: out must not be g");
    }
    const double* pg = g.data();
    double* po = out.mutable_data();
    {
        py::gil_scoped_release release;
        // runs of consecutive positions (a child's pixels are mostly runs of its parent's), copied whole
        std::vector<int64_t> run_at, run_len;
        for (int64_t b = 0; b < m;) {
            int64_t e = b + 1;
            while (e < m && pp[e] == pp[e - 1] + 1) ++e;
            run_at.push_back(b);
            run_len.push_back(e - b);
            b = e;
        }
        const size_t runs = run_at.size();
        for (int64_t a = 0; a < m; ++a) {
            const double* src = pg + pp[a] * n;
            double* dst = po + a * m;
            for (size_t r = 0; r < runs; ++r) {
                const int64_t b = run_at[r], len = run_len[r];
                if (len == 1)
                    dst[b] = src[pp[b]];
                else
                    std::copy(src + pp[b], src + pp[b] + len, dst + b);
            }
        }
    }
    return out;
}

py::array_t<double> label_py(const F64& L) {
    if (L.ndim() != 2 || L.shape(1) != 3) throw std::invalid_argument("_hdbscan_core.label: expected [m, 3]");
    const int64_t m = L.shape(0);
    py::array_t<double> out({m, (int64_t)4});
    const double* pl = L.data();
    double* po = out.mutable_data();
    const int64_t n = m + 1;
    for (int64_t e = 0; e < 2 * m; ++e) {
        const double v = pl[3 * (e / 2) + (e % 2)];
        if (!(v >= 0.0 && v < (double)n)) throw std::invalid_argument("_hdbscan_core.label: node out of range");
    }
    {
        py::gil_scoped_release release;
        label(pl, m, po);
    }
    return out;
}

py::tuple condense_py(const F64& h, int64_t min_cluster_size) {
    if (h.ndim() != 2 || h.shape(1) != 4 || h.shape(0) < 1)
        throw std::invalid_argument("_hdbscan_core.condense_tree: expected a single-linkage tree [n - 1, 4]");
    const int64_t m = h.shape(0);
    const double* ph = h.data();
    for (int64_t e = 0; e < m; ++e)
        for (int c = 0; c < 2; ++c) {
            const double v = ph[4 * e + c];
            if (!(v >= 0.0 && v < (double)(m + 1 + e)))  // a merge names points or earlier merges
                throw std::invalid_argument("_hdbscan_core.condense_tree: not a single-linkage tree");
        }
    Condensed c;
    {
        py::gil_scoped_release release;
        c.parent.reserve(2 * (m + 1));
        c.child.reserve(2 * (m + 1));
        c.lambda.reserve(2 * (m + 1));
        c.size.reserve(2 * (m + 1));
        condense(ph, m, min_cluster_size, c);
    }
    const auto k = (py::ssize_t)c.parent.size();
    py::array_t<int64_t> parent(k), child(k), size(k);
    py::array_t<double> lambda(k);
    std::copy(c.parent.begin(), c.parent.end(), parent.mutable_data());
    std::copy(c.child.begin(), c.child.end(), child.mutable_data());
    std::copy(c.lambda.begin(), c.lambda.end(), lambda.mutable_data());
    std::copy(c.size.begin(), c.size.end(), size.mutable_data());
    return py::make_tuple(parent, child, lambda, size);
}

}  // namespace

PYBIND11_MODULE(_hdbscan_core, mod) {
    mod.doc() = "HDBSCAN's generic single-linkage tree from a Gram matrix (see h2g_points/utils/csrc/hdbscan_core.cpp)";
    mod.def("mst", &mst_py, py::arg("g").noconvert(), py::arg("sq").noconvert(), py::arg("k"),
            py::arg("portable") = false, py::arg("upper_only") = false);
#if defined(__AVX512F__)
    mod.attr("simd") = "avx512";
#elif defined(__AVX2__)
    mod.attr("simd") = "avx2";
#else
    mod.attr("simd") = "portable";
#endif
    mod.def("core_distances2", &core2_py, py::arg("g").noconvert(), py::arg("sq").noconvert(), py::arg("k"),
            py::arg("portable") = false);
    mod.def("fill_lower", &fill_lower_py, py::arg("g").noconvert());
    mod.def("label", &label_py, py::arg("sorted_mst").noconvert());
    mod.def("submatrix", &submatrix_py, py::arg("g").noconvert(), py::arg("pos").noconvert(),
            py::arg("out") = py::none());
    mod.def("condense_tree", &condense_py, py::arg("single_linkage_tree").noconvert(), py::arg("min_cluster_size"));
}

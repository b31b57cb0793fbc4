// Tile binning, front-to-back compositing (forward) and back-to-front gradients (backward).
// Mirrors bin_tiles() and rasterize() in h2g_points/render/_torch_impl.py.
//
// Work is split by 16x16 tiles (OpenMP dynamic schedule). A tile gathers its splats (depth order) into
// a small array and, for each of its pixel blocks (4x4 for float, 4x2 for double: one SIMD group of
// L = 16 or 8 lanes), the list of splats whose alpha >= 1/255 ellipse can reach the block (its row and
// column ranges, computed once per splat). A group walks its block's list with branch-free steps: op
// exp(-sigma) is one exp2 with log2(op) and log2(e) folded in, and the cut-offs live in AVX-512 mask
// registers where the build has them. The forward records only the events some lane takes and sums the
// value channels per block row (4 lanes) over the events of that row. It stores the final transmittance
// and the number of list entries up to the last contributor. The backward recomputes the group's
// forward with the same step function (so the same decisions and the exact T, no division), then walks
// the group's events back to front with suffix recurrences. Gradients go to per-tile lane-vector
// accumulators and a tile-local v_values buffer, then per-thread buffers summed at the end (no atomics).

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <type_traits>

#include "rasterize.h"
#include "simd.h"

namespace h2g {

namespace {

using namespace simd;

inline int thread_id() {
#ifdef H2G_HAVE_OPENMP
    return omp_get_thread_num();
#else
    return 0;
#endif
}

// ---------------------------------------------------------------------------------------- sorting
// Stable LSD radix sort of splat ids by depth (> 0, so the IEEE bit pattern orders like the value);
// stability keeps equal depths in ascending id order, as the torch reference's stable sort does.
template <typename T>
void sort_by_depth(std::vector<int32_t>& ids, const T* depth) {
    using K = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
    const size_t n = ids.size();
    if (n < 2) return;
    std::vector<K> key(n), key2(n);
    std::vector<int32_t> tmp(n);
    for (size_t i = 0; i < n; ++i) std::memcpy(&key[i], &depth[ids[i]], sizeof(T));
    for (unsigned shift = 0; shift < 8 * sizeof(K); shift += 8) {
        size_t hist[257] = {0};
        for (size_t i = 0; i < n; ++i) ++hist[((key[i] >> shift) & 0xff) + 1];
        bool trivial = false;
        for (int b = 1; b <= 256; ++b)
            if (hist[b] == n) trivial = true;
        if (trivial) continue;
        for (int b = 0; b < 256; ++b) hist[b + 1] += hist[b];
        for (size_t i = 0; i < n; ++i) {
            const size_t d = hist[(key[i] >> shift) & 0xff]++;
            tmp[d] = ids[i];
            key2[d] = key[i];
        }
        ids.swap(tmp);
        key.swap(key2);
    }
}

// ---------------------------------------------------------------------------------------- tiles
// A SIMD group is a block of BW x BH pixels (4 x 4 for float, 4 x 2 for double): lane l is pixel
// (l % BW, l / BW) of the block, and the block's rows of BW lanes are its 4-lane sub-blocks. A 2D block
// meets far fewer splats per pixel than a 16 x 1 row segment (about 62 list entries per 4 x 4 block
// against 92 per row segment on the standard benchmark scene), and every per-splat step is per group.
constexpr int BW = 4;
template <typename T>
struct Block {
    static constexpr int L = simd::Simd<T>::L;
    static constexpr int BH = L / BW;
    static constexpr int NX = TILE / BW, NY = TILE / BH;
    static constexpr int N = NX * NY;  // blocks per tile (16 or 32: one bit each in a splat's mask)
};

template <typename T>
struct Packed {  // one splat as the compositing loops read it
    T x, y;         // mean2d
    T a, b, c;      // conic
    T op;           // opacity
    T z;            // depth
    T ha2, b2, c2;  // 0.5 a, b, 0.5 c times log2(e): sigma log2(e) = (ha2 dx + b2 dy) dx + c2 dy^2
    T lop;          // log2(opacity): op exp(-sigma) = 2^(lop - sigma log2(e))
    T iop;          // 1 / opacity (the backward's exp(-sigma) = alpha / opacity)
    int32_t py0, py1;  // image rows py0 .. py1 (inclusive; empty when py1 < py0) can reach alpha >= ALPHA_MIN
    int32_t px0, px1;  // and image columns px0 .. px1
};

// Every splat's packed record, computed once per call and gathered per tile. Called inside the
// kernel's parallel region: the loop is shared among its threads (ends with a barrier).
template <typename T>
void pack_all(const RasterIn<T>& in, Packed<T>* __restrict out) {
#pragma omp for schedule(static)
    for (int64_t g = 0; g < in.n; ++g) {
        Packed<T>& s = out[g];
        s.x = in.mean2d[2 * g], s.y = in.mean2d[2 * g + 1];
        s.a = in.conic[3 * g], s.b = in.conic[3 * g + 1], s.c = in.conic[3 * g + 2];
        s.op = in.opacity[g];
        s.z = in.depth[g];
        constexpr T log2e = T(1.4426950408889634074);
        s.ha2 = T(0.5) * log2e * s.a, s.b2 = log2e * s.b, s.c2 = T(0.5) * log2e * s.c;
        s.py0 = 0, s.py1 = -1, s.px0 = 0, s.px1 = -1;
        if (s.op > 0) {
            const T ln_op = std::log(s.op);
            s.lop = log2e * ln_op;
            s.iop = T(1) / s.op;
            // alpha = op exp(-sigma) < ALPHA_MIN  <=>  sigma > thr = log(op / ALPHA_MIN); the margins keep
            // the row cull conservative against rounding (borderline rows go to the exact test)
            const T thr = ln_op - T(std::log(ALPHA_MIN)) + T(1e-4);
            const T lim = thr + T(1e-3) + T(1e-4) * std::abs(thr);
            // on a row at offset dy the smallest sigma is 0.5 q dy^2 with q = c - b^2 / a (> 0): rows py
            // with |y - (py + 0.5)| <= half_h; columns likewise with a - b^2 / c
            const T q = s.c - s.b * s.b / s.a, qx = s.a - s.b * s.b / s.c;
            if (lim >= 0) {
                constexpr T inf = std::numeric_limits<T>::infinity(), big = T(1 << 30);
                const T half_h = q > 0 ? std::sqrt(2 * lim / q) : inf;
                const T half_w = qx > 0 ? std::sqrt(2 * lim / qx) : inf;
                const T lo = std::ceil(s.y - T(0.5) - half_h), hi = std::floor(s.y - T(0.5) + half_h);
                const T le = std::ceil(s.x - T(0.5) - half_w), ri = std::floor(s.x - T(0.5) + half_w);
                s.py0 = int32_t(std::max(T(-1), std::min(big, lo)));
                s.py1 = int32_t(std::max(T(-2), std::min(big, hi)));
                s.px0 = int32_t(std::max(T(-1), std::min(big, le)));
                s.px1 = int32_t(std::max(T(-2), std::min(big, ri)));
            }
        } else {
            s.lop = -std::numeric_limits<T>::infinity();
            s.iop = T(0);
        }
    }
}

// The indices i < n with (masks[i] & sel) != 0, in ascending order, written to out; returns their count.
// `masks` must be readable and `out` writable 15 entries past n (AVX-512: 16 at a time, compressed).
inline int select_indices(const int32_t* __restrict masks, int64_t n, uint32_t sel, int32_t* __restrict out) {
    int c = 0;
#if defined(__AVX512F__)
    const __m512i iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const __m512i vsel = _mm512_set1_epi32(int32_t(sel));
    for (int64_t i0 = 0; i0 < n; i0 += 16) {
        __mmask16 k = _mm512_test_epi32_mask(_mm512_loadu_si512(masks + i0), vsel);
        if (n - i0 < 16) k = __mmask16(k & ((1u << (n - i0)) - 1));
        _mm512_storeu_si512(out + c, _mm512_maskz_compress_epi32(k, _mm512_add_epi32(iota, _mm512_set1_epi32(int32_t(i0)))));
        c += __builtin_popcount(k);
    }
#else
    for (int64_t i = 0; i < n; ++i) {  // branch-free: every index is written, the count moves on a hit
        out[c] = int32_t(i);
        c += (uint32_t(masks[i]) & sel) != 0;
    }
#endif
    return c;
}

// A tile's splats in depth order, and for each of its pixel blocks the list of those that can reach it
// (the splat's row and column ranges meet the block's).
template <typename T>
struct TileLists {
    static constexpr int NB = Block<T>::N;
    std::vector<Packed<T>> sp;
    std::vector<int32_t> sid;
    int blk_off[NB + 1];
    std::vector<int32_t> blk_idx;
    std::vector<int32_t> bmask;  // per splat of the tile: bit (by NX + bx) set when it can reach block (bx, by)

    // rows of the [N, C] arrays in `pf` (up to 2, may be null) are prefetched for the tile's splats: their
    // first touch is a random access that otherwise stalls on the last-level cache
    void gather(const RasterIn<T>& in, const Packed<T>* __restrict packed, int tile, int tx, int ty,
                const T* pf0 = nullptr, const T* pf1 = nullptr) {
        constexpr int BH = Block<T>::BH, NX = Block<T>::NX;
        const int64_t b = in.offsets[tile], m = in.offsets[tile + 1] - b;
        const int64_t mp = (m + 15) / 16 * 16;
        sp.resize(size_t(m));
        sid.resize(size_t(m));
        bmask.assign(size_t(mp), 0);
        const int top = ty * TILE, left = tx * TILE;
        const size_t row = size_t(in.channels) * sizeof(T);
        for (int64_t j = 0; j < m; ++j) {
            if (j + 16 < m) __builtin_prefetch(&packed[in.ids[b + j + 16]]);
            const int32_t g = in.ids[b + j];
            const Packed<T>& s = packed[g];
            sp[j] = s;
            sid[j] = g;
            for (size_t off = 0; pf0 && off < row; off += 64)
                __builtin_prefetch(reinterpret_cast<const char*>(pf0 + int64_t(g) * in.channels) + off);
            for (size_t off = 0; pf1 && off < row; off += 64)
                __builtin_prefetch(reinterpret_cast<const char*>(pf1 + int64_t(g) * in.channels) + off, 1);
            const int ra = std::max(0, s.py0 - top), re = std::min(TILE - 1, s.py1 - top);
            const int ca = std::max(0, s.px0 - left), ce = std::min(TILE - 1, s.px1 - left);
            if (re >= ra && ce >= ca) {
                const int rb0 = ra / BH, rb1 = re / BH, cb0 = ca / BW, cb1 = ce / BW;
                const uint32_t cols = (2u << cb1) - (1u << cb0);  // NX = 4 bits per block row
                // one bit per block row rb0 .. rb1, at positions NX rb; times `cols` spreads it (no carries)
                const uint32_t rows = (0x11111111u >> (NX * (7 - rb1))) & (~0u << (NX * rb0));
                bmask[j] = int32_t(cols * rows);
            }
        }
#if defined(__AVX512F__)
        // block by block: the splats whose mask has the block's bit
        blk_idx.resize(size_t(m) * NB + 16);  // an upper bound; + 16: the vector stores write past the end
        blk_off[0] = 0;
        for (int r = 0; r < NB; ++r)
            blk_off[r + 1] = blk_off[r] + select_indices(bmask.data(), m, 1u << r, blk_idx.data() + blk_off[r]);
#else  // without compress: count per block, then place each splat in its blocks
        int cnt[NB] = {0};
        for (int64_t j = 0; j < m; ++j)
            for (uint32_t bits = uint32_t(bmask[j]); bits; bits &= bits - 1) ++cnt[__builtin_ctz(bits)];
        blk_off[0] = 0;
        for (int r = 0; r < NB; ++r) blk_off[r + 1] = blk_off[r] + cnt[r];
        blk_idx.resize(size_t(blk_off[NB]));
        int cur[NB];
        for (int r = 0; r < NB; ++r) cur[r] = blk_off[r];
        for (int64_t j = 0; j < m; ++j)  // ascending j: every block's list is in depth order
            for (uint32_t bits = uint32_t(bmask[j]); bits; bits &= bits - 1)
                blk_idx[size_t(cur[__builtin_ctz(bits)]++)] = int32_t(j);
#endif
    }
};

template <typename T>
inline void topk_insert(T* tw, int32_t* ti, int& cnt, int k, T w, int32_t id) {
    int pos;
    if (cnt == k) {
        if (!(w > tw[k - 1])) return;
        pos = k - 1;
    } else {
        pos = cnt++;
    }
    while (pos > 0 && tw[pos - 1] < w) {
        tw[pos] = tw[pos - 1];
        ti[pos] = ti[pos - 1];
        --pos;
    }
    tw[pos] = w;
    ti[pos] = id;
}

// Branch-free insertion of (w, id) into a lane's top list held in one vector (K <= L), sorted by
// decreasing weight with 0 padding: entries >= w stay, w takes the next slot, the rest shift by one.
// lanes moved up by one; lane 0 takes lane 0 of `first`
#if defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12)
inline Simd<float>::M shift_right(Simd<float>::M v, Simd<float>::M first) {
#if defined(__AVX512F__)
    return __builtin_shufflevector(v, first, 16, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14);
#else
    return __builtin_shufflevector(v, first, 8, 0, 1, 2, 3, 4, 5, 6);
#endif
}
inline Simd<double>::M shift_right(Simd<double>::M v, Simd<double>::M first) {
    return __builtin_shufflevector(v, first, 8, 0, 1, 2, 3, 4, 5, 6);
}
#else
template <typename M>
inline M shift_right(M v, M first) {
    M r;
    r[0] = first[0];
    for (unsigned l = 1; l < sizeof(M) / sizeof(v[0]); ++l) r[l] = v[l - 1];
    return r;
}
#endif
template <typename T>
inline void topk_insert_vec(typename Simd<T>::V& tw, typename Simd<T>::M& ti, T w, int32_t id) {
    using V = typename Simd<T>::V;
    using M = typename Simd<T>::M;
    const M stay = tw >= w;
    const M stay_prev = shift_right(stay, M{} - 1);  // slot i follows an entry that stays
    const V tw_shift = (V)shift_right((M)tw, M{});
    const M ti_shift = shift_right(ti, M{});
    tw = stay ? tw : (stay_prev ? V{} + w : tw_shift);
    ti = stay ? ti : (stay_prev ? M{} + id : ti_shift);
}

// out[l][c0 .. c0 + NB L) = sum_k w[ev[k]][lane0 + l] * values[id[ev[k]]][...] for 4 lanes at once: NB
// vectors per lane in registers (independent FMA chains), each value row loaded once for the 4 lanes.
template <typename T, int NB>
inline void axpy_block(int nev, const int32_t* __restrict ev, const typename Simd<T>::V* __restrict ew,
                       const int32_t* __restrict eid, int lane0, int nl, const T* __restrict values, int C, int c0,
                       T* const out[4]) {
    using V = typename Simd<T>::V;
    constexpr int VL = Simd<T>::L;
    V acc[4][NB];
    for (int l = 0; l < 4; ++l)
        for (int u = 0; u < NB; ++u) acc[l][u] = V{};
    for (int k = 0; k < nev; ++k) {
        const int e = ev[k];
        const T* v = values + int64_t(eid[e]) * C + c0;
        V vv[NB];
        for (int u = 0; u < NB; ++u) vv[u] = vload(v + u * VL);
        for (int l = 0; l < 4; ++l) {
            const T w = ew[e][lane0 + l];
            for (int u = 0; u < NB; ++u) acc[l][u] += w * vv[u];
        }
    }
    for (int l = 0; l < nl; ++l)
        for (int u = 0; u < NB; ++u) vstore(out[l] + c0 + u * VL, acc[l][u]);
}

// out[l][0..C) = sum_k w[ev[k]][lane0 + l] * values[id[ev[k]]][0..C) for the lanes lane0 .. lane0 + nl
// (ev: the events in which some of these lanes take part)
template <typename T>
inline void gather_axpy4(int nev, const int32_t* __restrict ev, const typename Simd<T>::V* __restrict ew,
                         const int32_t* __restrict eid, int lane0, int nl, const T* __restrict values, int C,
                         T* const out[4]) {
    constexpr int VL = Simd<T>::L;
    int c0 = 0;
    for (; c0 + 4 * VL <= C; c0 += 4 * VL) axpy_block<T, 4>(nev, ev, ew, eid, lane0, nl, values, C, c0, out);
    for (; c0 + 2 * VL <= C; c0 += 2 * VL) axpy_block<T, 2>(nev, ev, ew, eid, lane0, nl, values, C, c0, out);
    for (; c0 + VL <= C; c0 += VL) axpy_block<T, 1>(nev, ev, ew, eid, lane0, nl, values, C, c0, out);
    if (c0 < C) {  // remainder channels, scalar
        for (int l = 0; l < nl; ++l)
            for (int c = c0; c < C; ++c) out[l][c] = 0;
        for (int k = 0; k < nev; ++k) {
            const T* v = values + int64_t(eid[ev[k]]) * C;
            for (int l = 0; l < nl; ++l) {
                const T w = ew[ev[k]][lane0 + l];
                for (int c = c0; c < C; ++c) out[l][c] += w * v[c];
            }
        }
    }
}

// One front-to-back step of a SIMD group over splat s: the single definition of the cut-offs, shared by
// the forward and by the backward's recomputation. Lanes that do not take part (done, sigma < 0,
// alpha < ALPHA_MIN, or the terminating splat) get alpha = 0, which leaves T exactly unchanged and adds
// zero weight. op exp(-sigma) is evaluated as one 2^(log2(op) - sigma log2(e)) (the scale by log2(e) is
// folded into the packed conic), which differs from the reference's product by rounding only.
template <typename T>
struct Step {
    using V = typename Simd<T>::V;
    using K = typename Mask<T>::K;
    V alpha;  // effective alpha (0 where the lane does not take this splat)
    V raw;    // op exp(-sigma), unclamped
    V tb;     // transmittance in front of the splat
    K take;   // the lane composites this splat
    K term;   // the lane stops here (this splat excluded)
    K free;   // take and alpha not clamped (the clamp passes no gradient)
};

template <typename T>
inline Step<T> composite_step(const Packed<T>& s, const typename Simd<T>::V& fx, const typename Simd<T>::V& fy,
                              typename Simd<T>::V& tr, typename Mask<T>::K done) {
    using V = typename Simd<T>::V;
    using K = typename Mask<T>::K;
    Step<T> o;
    const V dx = s.x - fx, dy = s.y - fy;
    const V s2 = (s.ha2 * dx + s.b2 * dy) * dx + (s.c2 * dy) * dy;  // sigma log2(e)
    o.raw = vexp2(s.lop - s2);
    const K ok = ge_m(kandn(ge(s2, V{}), done), o.raw, V{} + T(ALPHA_MIN));
    const V alpha = min_or_zero(ok, o.raw, V{} + T(ALPHA_MAX));
    const V next = tr - tr * alpha;
    o.term = le_m(ok, next, V{} + T(T_MIN));  // only lanes with alpha > 0 can reach it
    o.take = kandn(ok, o.term);
    o.alpha = zero_unless(o.take, alpha);
    o.free = le_m(o.take, o.raw, V{} + T(ALPHA_MAX));
    o.tb = tr;
    tr = select(o.take, next, tr);
    return o;
}

// --------------------------------------------------------------------------------------- forward
// CC: channels known at compile time (0: any). Small C accumulates channel-major in registers while
// scanning; larger C records the (splat, weights) events of the group and then sums them pixel by pixel.
template <typename T, int CC>
void fwd_impl(const RasterIn<T>& in, T* color, T* t_final, T* depth_sum, int32_t* n_contrib, int top_k,
              int64_t* top_ids, T* top_w, int threads) {
    using S = Simd<T>;
    using V = typename S::V;
    using M = typename S::M;
    using K = typename Mask<T>::K;
    constexpr int L = S::L;
    constexpr int BH = Block<T>::BH;
    constexpr int NBLK = BH;  // 4-lane sub-blocks (block rows) of a group
    const int C = CC > 0 ? CC : in.channels;
    const bool deferred = CC > 0 ? CC >= 16 : C >= 16;
    const int W = in.width, H = in.height;
    const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
    const int n_tiles = tiles_x * tiles_y;
    const T* __restrict values = in.values;
    // every record is written by pack_all: no zero-filling of the buffer
    const std::unique_ptr<Packed<T>[]> packed_buf(new Packed<T>[size_t(in.n) + 1]);
    Packed<T>* const packed = packed_buf.get();
    const V lane_x = lane_offsets<T>(BW, 0), lane_y = lane_offsets<T>(BW, 1);
#pragma omp parallel num_threads(threads)
    {
        pack_all(in, packed);
        TileLists<T> tl;
        std::vector<V> dyn_acc(CC > 0 || deferred ? 0 : C);
        std::vector<V> ev_w;
        std::vector<int32_t> ev_id;
        std::vector<int32_t> blk;  // [NBLK][blk_stride]: per 4-lane block, the events it takes part in
        int blk_stride = 0;
        std::vector<int32_t> ev_bits;  // per event: the lanes that take it (bit l)
        const int kk = std::max(top_k, 1);
        std::vector<T> tw(size_t(L) * kk);
        std::vector<int32_t> ti(size_t(L) * kk);
        std::vector<V> vtw(L);  // top lists as vectors when K <= L
        std::vector<M> vti(L);
#pragma omp for schedule(dynamic, 1)
        for (int tile = 0; tile < n_tiles; ++tile) {
            const int ty = tile / tiles_x, tx = tile % tiles_x;
            tl.gather(in, packed, tile, tx, ty, C >= 8 ? values : nullptr);
            const Packed<T>* __restrict s = tl.sp.data();
            const int32_t* __restrict sid = tl.sid.data();
            if (deferred) {
                ev_w.resize(tl.sp.size() + 1);  // + 1: the branch-free recording writes one past
                ev_id.resize(tl.sp.size() + 1);
                blk_stride = int(tl.sp.size()) + 32;  // + 32: the vector stores write past the count
                blk.resize(size_t(NBLK) * blk_stride);
                ev_bits.resize(tl.sp.size() + 32);
            }
            for (int bi = 0; bi < Block<T>::N; ++bi) {
                const int x0 = tx * TILE + (bi % Block<T>::NX) * BW;
                const int y0 = ty * TILE + (bi / Block<T>::NX) * BH;
                if (x0 >= W || y0 >= H) continue;
                const int32_t* rows = tl.blk_idx.data() + tl.blk_off[bi];
                const int nrow = tl.blk_off[bi + 1] - tl.blk_off[bi];
                {
                    const V fx = lane_x + (T(x0) + T(0.5)), fy = lane_y + (T(y0) + T(0.5));
                    // lanes beyond the image never take part
                    K done = kor(ge(lane_x + T(x0), V{} + T(W)), ge(lane_y + T(y0), V{} + T(H)));
                    V fixed_acc[CC > 0 && CC < 16 ? CC : 1];
                    V* __restrict acc = CC > 0 ? fixed_acc : dyn_acc.data();
                    if (!deferred)
                        for (int c = 0; c < C; ++c) acc[c] = V{};
                    V tr = V{} + T(1), dacc = V{}, last = V{};
                    int cnt[L] = {0};
                    V kth = V{};  // per lane: the K-th largest weight so far (0 until K are kept)
                    if (top_k && top_k <= L)
                        for (int l = 0; l < L; ++l) vtw[l] = V{}, vti[l] = M{} - 1;
                    int nev = 0;
                    int bcnt[NBLK] = {0};
                    for (int k = 0; k < nrow; ++k) {  // branch-free over the block's list
                        const int j = rows[k];
                        const Step<T> st = composite_step(s[j], fx, fy, tr, done);
                        const V w = st.alpha * st.tb;
                        last = select(st.take, V{} + T(j + 1), last);
                        dacc += w * s[j].z;
                        if (deferred) {  // events where some lane takes the splat, and which lanes
                            const uint32_t bits = kbits(st.take);
                            ev_w[nev] = w;
                            ev_id[nev] = sid[j];
                            ev_bits[nev] = int32_t(bits);
                            nev += bits != 0;
                        } else {
                            const T* __restrict v = values + int64_t(sid[j]) * C;
                            for (int c = 0; c < C; ++c) acc[c] += w * v[c];
                        }
                        if (top_k) {  // lanes whose weight beats their current K-th largest
                            uint32_t bits = kbits(gt(w, kth));
                            while (bits) {
                                const int l = __builtin_ctz(bits);
                                bits &= bits - 1;
                                if (top_k <= L) {
                                    topk_insert_vec<T>(vtw[l], vti[l], w[l], sid[j]);
                                    kth[l] = vtw[l][top_k - 1];
                                } else {
                                    topk_insert(&tw[l * kk], &ti[l * kk], cnt[l], top_k, w[l], sid[j]);
                                    if (cnt[l] == top_k) kth[l] = tw[l * kk + top_k - 1];
                                }
                            }
                        }
                        if (kany(st.term)) {
                            done = kor(done, st.term);
                            if (kall(done)) break;
                        }
                    }
                    const int nx = std::min(BW, W - x0);  // valid lanes per block row
                    if (deferred) {  // per block row (4 lanes), the events in which some of its lanes take part
                        for (int q = 0; q < NBLK; ++q)
                            bcnt[q] = select_indices(ev_bits.data(), nev, 15u << (4 * q), blk.data() + q * blk_stride);
                        for (int q = 0; q < BH && y0 + q < H; ++q) {
                            const int64_t pixq = int64_t(y0 + q) * W + x0;
                            T* outs[4];
                            for (int l = 0; l < 4; ++l) outs[l] = color + (pixq + std::min(l, nx - 1)) * C;
                            gather_axpy4<T>(bcnt[q], blk.data() + q * blk_stride, ev_w.data(), ev_id.data(), 4 * q,
                                            nx, values, C, outs);
                        }
                    } else {
                        for (int l = 0; l < L; ++l) {
                            if (l % BW >= nx || y0 + l / BW >= H) continue;
                            T* out = color + (int64_t(y0 + l / BW) * W + x0 + l % BW) * C;
                            for (int c = 0; c < C; ++c) out[c] = acc[c][l];
                        }
                    }
                    for (int l = 0; l < L; ++l) {
                        if (l % BW >= nx || y0 + l / BW >= H) continue;
                        const int64_t pix = int64_t(y0 + l / BW) * W + x0 + l % BW;
                        t_final[pix] = tr[l];
                        depth_sum[pix] = dacc[l];
                        n_contrib[pix] = int32_t(last[l]);
                        if (top_k) {
                            int64_t* oi = top_ids + pix * top_k;
                            T* ow = top_w + pix * top_k;
                            if (top_k <= L) {  // 0 weight padding carries id -1
                                for (int k = 0; k < top_k; ++k) oi[k] = int64_t(vti[l][k]), ow[k] = vtw[l][k];
                            } else {
                                for (int k = 0; k < cnt[l]; ++k) oi[k] = ti[l * kk + k], ow[k] = tw[l * kk + k];
                                for (int k = cnt[l]; k < top_k; ++k) oi[k] = -1, ow[k] = 0;
                            }
                        }
                    }
                }
            }
        }
    }
}

// rows ej[e] of the tile's v_values buffer += sum_l w[e][l] * drow[l][c0 .. c0 + NB L) for every event e,
// four events at a time (NB vectors per event in registers: independent FMA chains, each row of drow
// loaded once per block).
template <typename T, int NB>
inline void add_wdc(int nev, const typename Simd<T>::V* __restrict ew, const int32_t* __restrict ej,
                    const T* __restrict drow, int C, int c0, T* __restrict tval) {
    using V = typename Simd<T>::V;
    constexpr int L = Simd<T>::L;
    int e = 0;
    for (; e + 4 <= nev; e += 4) {
        V acc[4][NB];
        for (int u = 0; u < 4; ++u)
            for (int q = 0; q < NB; ++q) acc[u][q] = V{};
        for (int l = 0; l < L; ++l) {
            V d[NB];
            for (int q = 0; q < NB; ++q) d[q] = vload(drow + l * C + c0 + q * L);
            for (int u = 0; u < 4; ++u) {
                const T wl = ew[e + u][l];
                for (int q = 0; q < NB; ++q) acc[u][q] += wl * d[q];
            }
        }
        for (int u = 0; u < 4; ++u) {
            T* out = tval + int64_t(ej[e + u]) * C + c0;
            for (int q = 0; q < NB; ++q) vstore(out + q * L, vload(out + q * L) + acc[u][q]);
        }
    }
    for (; e < nev; ++e) {
        V acc[NB];
        for (int q = 0; q < NB; ++q) acc[q] = V{};
        for (int l = 0; l < L; ++l) {
            const T wl = ew[e][l];
            for (int q = 0; q < NB; ++q) acc[q] += wl * vload(drow + l * C + c0 + q * L);
        }
        T* out = tval + int64_t(ej[e]) * C + c0;
        for (int q = 0; q < NB; ++q) vstore(out + q * L, vload(out + q * L) + acc[q]);
    }
}

// -------------------------------------------------------------------------------------- backward
constexpr int GEO = 8;   // per-splat gradient slots: mean2d x, y, conic a, b, c, opacity, depth
constexpr int TGEO = 7;  // per-tile lane-vector accumulators reduced into the GEO slots

// Per SIMD group, in four passes over the group's events (splats of its block list up to the last
// contributor): (1) recompute the forward front to back with composite_step (exact T, no division),
// storing alpha and T in front; (2) g = <v_color, values_j> for every event, register-blocked;
// (3) back to front: the alpha cotangent from suffix recurrences, and the geometric gradients as lane
// vectors per tile entry (reduced once per tile); (4) v_values_j += sum over pixels of w v_color,
// register-blocked (for C <= 8 this is folded into (3) as lane vectors).
template <typename T, int CC>
void bwd_impl(const RasterIn<T>& in, const T* t_final, const int32_t* n_contrib, const T* v_color,
              const T* v_t_final, const T* v_depth_sum, T* v_mean2d, T* v_conic, T* v_opacity, T* v_values,
              T* v_depth, int threads) {
    using S = Simd<T>;
    using V = typename S::V;
    using K = typename Mask<T>::K;
    constexpr int L = S::L;
    const int C = CC > 0 ? CC : in.channels;
    const bool small_c = C <= 8;  // v_values as lane vectors per tile entry
    const int W = in.width, H = in.height;
    const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
    const int n_tiles = tiles_x * tiles_y;
    const int64_t n = in.n;
    const T* __restrict values = in.values;
    threads = std::max(1, std::min(threads, n_tiles));
    // every record is written by pack_all: no zero-filling of the buffer
    const std::unique_ptr<Packed<T>[]> packed_buf(new Packed<T>[size_t(in.n) + 1]);
    Packed<T>* const packed = packed_buf.get();
    constexpr int BH = Block<T>::BH;
    const V lane_x = lane_offsets<T>(BW, 0), lane_y = lane_offsets<T>(BW, 1);
    std::vector<std::vector<T>> geo_bufs, val_bufs;
    int team = 1;
#pragma omp parallel num_threads(threads)
    {
#pragma omp single
        {
#ifdef H2G_HAVE_OPENMP
            team = omp_get_num_threads();
#endif
            geo_bufs.resize(team);
            val_bufs.resize(team);
        }  // implicit barrier
        const int tid = thread_id();
        geo_bufs[tid].assign(size_t(n) * GEO, T(0));
        if (tid > 0) val_bufs[tid].assign(size_t(n) * C, T(0));
        if (tid == 0) std::fill(v_values, v_values + n * C, T(0));
        pack_all(in, packed);  // ends with a barrier
        T* __restrict geo = geo_bufs[tid].data();
        T* __restrict gval = tid > 0 ? val_bufs[tid].data() : v_values;
        TileLists<T> tl;
        std::vector<V> tacc;                  // [M][TGEO (+ C if small_c)] lane-vector accumulators
        std::vector<uint8_t> touched;         // [M]
        std::vector<T> tval;                  // [M][C] the tile's v_values rows (C > 8), zero between tiles
        std::vector<V> dcv(C);                // v_color of the group, channel-major
        std::vector<T> dcrow(size_t(L) * C);  // v_color of the group, pixel-major (zero-padded copy)
        std::vector<V> e_alpha, e_tb, e_g;  // per event of the group
        std::vector<K> e_free;
        std::vector<int32_t> e_j;
        const int stride = TGEO + (small_c ? C : 0);
#pragma omp for schedule(dynamic, 1)
        for (int tile = 0; tile < n_tiles; ++tile) {
            const int ty = tile / tiles_x, tx = tile % tiles_x;
            bool gathered = false;
            for (int bi = 0; bi < Block<T>::N; ++bi) {
                const int x0 = tx * TILE + (bi % Block<T>::NX) * BW;
                const int y0 = ty * TILE + (bi / Block<T>::NX) * BH;
                if (x0 >= W || y0 >= H) continue;
                const int nx = std::min(BW, W - x0), ny = std::min(BH, H - y0);  // valid columns, rows
                {
                    int jmax = 0;
                    for (int q = 0; q < ny; ++q)
                        for (int l = 0; l < nx; ++l) jmax = std::max(jmax, n_contrib[int64_t(y0 + q) * W + x0 + l]);
                    if (jmax == 0) continue;
                    if (!gathered) {
                        tl.gather(in, packed, tile, tx, ty, C >= 8 ? values : nullptr, small_c ? nullptr : gval);
                        const size_t m = tl.sp.size();
                        if (tacc.size() < m * stride) tacc.resize(m * stride);
                        if (!small_c && tval.size() < m * C) tval.resize(m * C, T(0));  // zero between tiles
                        touched.assign(m, 0);
                        if (e_alpha.size() < m) {
                            e_alpha.resize(m), e_tb.resize(m), e_g.resize(m);
                            e_free.resize(m), e_j.resize(m);
                        }
                        gathered = true;
                    }
                    const Packed<T>* __restrict s = tl.sp.data();
                    const int32_t* rows = tl.blk_idx.data() + tl.blk_off[bi];
                    const int nrow = tl.blk_off[bi + 1] - tl.blk_off[bi];
                    const V fx = lane_x + (T(x0) + T(0.5)), fy = lane_y + (T(y0) + T(0.5));

                    // (1) forward recomputation, identical to the forward kernel's decisions
                    // (events where no lane takes the splat are dropped: they contribute nothing)
                    V tr = V{} + T(1);
                    K done = kor(ge(lane_x + T(x0), V{} + T(W)), ge(lane_y + T(y0), V{} + T(H)));
                    int nev = 0;
                    for (int k = 0; k < nrow && rows[k] < jmax; ++k) {
                        const int j = rows[k];
                        const Step<T> st = composite_step(s[j], fx, fy, tr, done);
                        e_alpha[nev] = st.alpha, e_tb[nev] = st.tb;
                        e_free[nev] = st.free;
                        e_j[nev] = j;
                        nev += kany(st.take);
                        if (kany(st.term)) done = kor(done, st.term);
                    }
                    if (nev == 0) continue;

                    // the group's cotangents, pixel-major rows (zero for lanes outside the image)
                    V dT = V{}, dD = V{};
                    for (int l = 0; l < L; ++l) {
                        if (l % BW >= nx || l / BW >= ny) continue;
                        const int64_t pix = int64_t(y0 + l / BW) * W + x0 + l % BW;
                        dT[l] = v_t_final[pix], dD[l] = v_depth_sum[pix];
                    }
                    for (int q = 0; q < BH; ++q) {
                        T* dst = dcrow.data() + size_t(q) * BW * C;
                        const int n_ok = q < ny ? nx : 0;
                        if (n_ok) std::memcpy(dst, v_color + (int64_t(y0 + q) * W + x0) * C, sizeof(T) * size_t(n_ok) * C);
                        if (n_ok < BW) std::fill(dst + size_t(n_ok) * C, dst + size_t(BW) * C, T(0));
                    }
                    const T* __restrict drow = dcrow.data();
                    for (int c = 0; c < C; ++c)
                        for (int l = 0; l < L; ++l) dcv[c][l] = drow[l * C + c];

                    // (2) g = <v_color, values_j>, eight events at a time (each v_color vector loaded once
                    // for eight FMA chains)
                    {
                        int e = 0;
                        for (; e + 8 <= nev; e += 8) {
                            const T* vr[8];
                            for (int u = 0; u < 8; ++u) vr[u] = values + int64_t(tl.sid[e_j[e + u]]) * C;
                            V g[8];
                            for (int u = 0; u < 8; ++u) g[u] = V{};
                            for (int c = 0; c < C; ++c) {
                                const V d = dcv[c];
                                for (int u = 0; u < 8; ++u) g[u] += d * vr[u][c];
                            }
                            for (int u = 0; u < 8; ++u) e_g[e + u] = g[u];
                        }
                        for (; e + 4 <= nev; e += 4) {
                            const T* v0 = values + int64_t(tl.sid[e_j[e]]) * C;
                            const T* v1 = values + int64_t(tl.sid[e_j[e + 1]]) * C;
                            const T* v2 = values + int64_t(tl.sid[e_j[e + 2]]) * C;
                            const T* v3 = values + int64_t(tl.sid[e_j[e + 3]]) * C;
                            V g0 = V{}, g1 = V{}, g2 = V{}, g3 = V{};
                            for (int c = 0; c < C; ++c) {
                                const V d = dcv[c];
                                g0 += d * v0[c], g1 += d * v1[c], g2 += d * v2[c], g3 += d * v3[c];
                            }
                            e_g[e] = g0, e_g[e + 1] = g1, e_g[e + 2] = g2, e_g[e + 3] = g3;
                        }
                        for (; e < nev; ++e) {
                            const T* v = values + int64_t(tl.sid[e_j[e]]) * C;
                            V g0 = V{};
                            for (int c = 0; c < C; ++c) g0 += dcv[c] * v[c];
                            e_g[e] = g0;
                        }
                    }

                    // (3) back to front
                    V grec = V{}, drec = V{}, suffix = V{} + T(1);  // suffix: prod (1 - alpha) behind
                    for (int e = nev - 1; e >= 0; --e) {
                        const int j = e_j[e];
                        const V alpha = e_alpha[e], tb = e_tb[e], g = e_g[e];
                        const V w = alpha * tb;
                        const V om = T(1) - alpha;
                        const T z = s[j].z;
                        // d/d alpha of color.v_color + depth_sum dD + t_final dT (t_final = tb om suffix)
                        const V v_alpha = tb * (g - grec) + tb * dD * (z - drec) - dT * tb * suffix;
                        grec = alpha * g + om * grec;
                        drec = alpha * z + om * drec;
                        suffix *= om;
                        e_tb[e] = w;  // kept for (4)
                        V* __restrict ta = &tacc[size_t(j) * stride];
                        if (!touched[j]) {  // zeroed on first use
                            for (int q = 0; q < stride; ++q) ta[q] = V{};
                            touched[j] = 1;
                        }
                        const K fr = e_free[e];
                        // free lanes: d alpha / d sigma = -alpha, d alpha / d op = alpha / op (1 / op at the reduce)
                        const V va = zero_unless(fr, v_alpha * alpha);
                        const V vs = -va;
                        const V dx = s[j].x - fx, dy = s[j].y - fy;
                        const V vsx = vs * dx, vsy = vs * dy;
                        ta[0] += s[j].a * vsx + s[j].b * vsy;  // v_mean2d x
                        ta[1] += s[j].b * vsx + s[j].c * vsy;  // v_mean2d y
                        ta[2] += vsx * dx;                     // 2 v_conic a
                        ta[3] += vsx * dy;                     // v_conic b
                        ta[4] += vsy * dy;                     // 2 v_conic c
                        ta[5] += va;                                 // v_opacity * op
                        ta[6] += w * dD;                             // v_depth
                        if (small_c)
                            for (int q = 0; q < C; ++q) ta[TGEO + q] += w * dcv[q];
                    }

                    // (4) v_values_j += sum_l w_l v_color_l
                    if (!small_c) {
                        int c0 = 0;
                        T* __restrict tv = tval.data();
                        for (; c0 + 4 * L <= C; c0 += 4 * L) add_wdc<T, 4>(nev, e_tb.data(), e_j.data(), drow, C, c0, tv);
                        for (; c0 + 2 * L <= C; c0 += 2 * L) add_wdc<T, 2>(nev, e_tb.data(), e_j.data(), drow, C, c0, tv);
                        for (; c0 + L <= C; c0 += L) add_wdc<T, 1>(nev, e_tb.data(), e_j.data(), drow, C, c0, tv);
                        for (int e = 0; c0 < C && e < nev; ++e) {  // remainder channels, scalar
                            T* __restrict out = tv + int64_t(e_j[e]) * C;
                            for (int l = 0; l < L; ++l) {
                                const T wl = e_tb[e][l];
                                for (int q = c0; q < C; ++q) out[q] += wl * drow[l * C + q];
                            }
                        }
                    }
                }
            }
            if (gathered) {  // reduce the tile's lane vectors into the thread's per-splat buffers
                const int m = int(tl.sp.size());
                for (int j = 0; j < m; ++j) {
                    if (!touched[j]) continue;
                    const V* ta = &tacc[size_t(j) * stride];
                    T* gg = geo + int64_t(tl.sid[j]) * GEO;
                    gg[0] += hsum<T>(ta[0]);
                    gg[1] += hsum<T>(ta[1]);
                    gg[2] += T(0.5) * hsum<T>(ta[2]);
                    gg[3] += hsum<T>(ta[3]);
                    gg[4] += T(0.5) * hsum<T>(ta[4]);
                    gg[5] += hsum<T>(ta[5]) * tl.sp[j].iop;
                    gg[6] += hsum<T>(ta[6]);
                    T* out = gval + int64_t(tl.sid[j]) * C;
                    if (small_c) {
                        for (int q = 0; q < C; ++q) out[q] += hsum<T>(ta[TGEO + q]);
                    } else {  // flush the tile's v_values row, leaving the buffer zero for the next tile
                        T* __restrict tv = tval.data() + int64_t(j) * C;
                        int q = 0;
                        for (; q + L <= C; q += L) {
                            vstore(out + q, vload(out + q) + vload(tv + q));
                            vstore(tv + q, V{});
                        }
                        for (; q < C; ++q) out[q] += tv[q], tv[q] = T(0);
                    }
                }
            }
        }
        // reduce the per-thread buffers
#pragma omp for schedule(static)
        for (int64_t i = 0; i < n; ++i) {
            T acc[GEO] = {0};
            for (int t = 0; t < team; ++t) {
                const T* g = geo_bufs[t].data() + i * GEO;
                for (int q = 0; q < GEO; ++q) acc[q] += g[q];
            }
            v_mean2d[2 * i] = acc[0], v_mean2d[2 * i + 1] = acc[1];
            v_conic[3 * i] = acc[2], v_conic[3 * i + 1] = acc[3], v_conic[3 * i + 2] = acc[4];
            v_opacity[i] = acc[5];
            v_depth[i] = acc[6];
            T* out = v_values + i * C;
            for (int t = 1; t < team; ++t) {
                const T* g = val_bufs[t].data() + i * C;
                for (int q = 0; q < C; ++q) out[q] += g[q];
            }
        }
    }
    (void)t_final;
}

}  // namespace

// ------------------------------------------------------------------------------------ public API
template <typename T>
void bin_tiles(int64_t n, const T* depth, const int32_t* rect, int tiles_x, int tiles_y, int threads,
               std::vector<int64_t>& offsets, std::vector<int32_t>& ids) {
    const int n_tiles = tiles_x * tiles_y;
    std::vector<int32_t> vis;
    vis.reserve(size_t(n));
    for (int64_t i = 0; i < n; ++i) {
        const int32_t* r = rect + 4 * i;
        if (r[2] > r[0] && r[3] > r[1]) vis.push_back(int32_t(i));
    }
    sort_by_depth(vis, depth);
    // parallel stable counting sort by tile: chunk p of the depth-ordered list goes after chunks < p
    const int64_t nv = int64_t(vis.size());
    const int parts = int(std::max<int64_t>(1, std::min<int64_t>(threads, nv / 4096 + 1)));
    std::vector<std::vector<int64_t>> counts(parts, std::vector<int64_t>(n_tiles, 0));
    offsets.assign(size_t(n_tiles) + 1, 0);
#pragma omp parallel num_threads(parts)
    {
#pragma omp for schedule(static, 1)
        for (int p = 0; p < parts; ++p) {
            int64_t* cnt = counts[p].data();
            for (int64_t q = nv * p / parts; q < nv * (p + 1) / parts; ++q) {
                const int32_t* r = rect + 4 * int64_t(vis[q]);
                for (int y = r[1]; y < r[3]; ++y)
                    for (int x = r[0]; x < r[2]; ++x) ++cnt[y * tiles_x + x];
            }
        }
#pragma omp single
        {
            for (int t = 0; t < n_tiles; ++t) {
                int64_t run = offsets[t];
                for (int p = 0; p < parts; ++p) {
                    const int64_t c = counts[p][t];
                    counts[p][t] = run;  // becomes the write cursor of part p in tile t
                    run += c;
                }
                offsets[t + 1] = run;
            }
            ids.resize(size_t(offsets[n_tiles]));
        }  // implicit barrier
#pragma omp for schedule(static, 1)
        for (int p = 0; p < parts; ++p) {
            int64_t* cur = counts[p].data();
            for (int64_t q = nv * p / parts; q < nv * (p + 1) / parts; ++q) {
                const int32_t* r = rect + 4 * int64_t(vis[q]);
                for (int y = r[1]; y < r[3]; ++y)
                    for (int x = r[0]; x < r[2]; ++x) ids[cur[y * tiles_x + x]++] = vis[q];
            }
        }
    }
}

#define H2G_CHANNEL_CASES(CALL) \
    switch (in.channels) {      \
        case 1: CALL(1); break; \
        case 2: CALL(2); break; \
        case 3: CALL(3); break; \
        case 4: CALL(4); break; \
        case 8: CALL(8); break; \
        case 16: CALL(16); break; \
        case 32: CALL(32); break; \
        case 64: CALL(64); break; \
        default: CALL(0); break; \
    }

template <typename T>
void rasterize_fwd(const RasterIn<T>& in, T* color, T* t_final, T* depth_sum, int32_t* n_contrib, int top_k,
                   int64_t* top_ids, T* top_w, int threads) {
#define H2G_FWD(CC) fwd_impl<T, CC>(in, color, t_final, depth_sum, n_contrib, top_k, top_ids, top_w, threads)
    H2G_CHANNEL_CASES(H2G_FWD)
#undef H2G_FWD
}

template <typename T>
void rasterize_bwd(const RasterIn<T>& in, const T* t_final, const int32_t* n_contrib, const T* v_color,
                   const T* v_t_final, const T* v_depth_sum, T* v_mean2d, T* v_conic, T* v_opacity,
                   T* v_values, T* v_depth, int threads) {
#define H2G_BWD(CC)                                                                                     \
    bwd_impl<T, CC>(in, t_final, n_contrib, v_color, v_t_final, v_depth_sum, v_mean2d, v_conic, v_opacity, \
                    v_values, v_depth, threads)
    H2G_CHANNEL_CASES(H2G_BWD)
#undef H2G_BWD
}

#define H2G_INSTANTIATE(T)                                                                                   \
    template void bin_tiles<T>(int64_t, const T*, const int32_t*, int, int, int, std::vector<int64_t>&,      \
                               std::vector<int32_t>&);                                                       \
    template void rasterize_fwd<T>(const RasterIn<T>&, T*, T*, T*, int32_t*, int, int64_t*, T*, int);       \
    template void rasterize_bwd<T>(const RasterIn<T>&, const T*, const int32_t*, const T*, const T*, const T*, \
                                   T*, T*, T*, T*, T*, int);
H2G_INSTANTIATE(float)
H2G_INSTANTIATE(double)

}  // namespace h2g

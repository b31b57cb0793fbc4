// SIMD helpers shared by the kernels: GCC/Clang vector extensions (64-byte vectors: 16 floats or 8
// doubles), so that the compiler emits AVX-512, AVX2 or SSE as the build machine allows.
#pragma once
#include <cmath>
#include <cstdint>
#include <cstring>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

namespace h2g {
namespace simd {

template <typename T>
struct Simd;
// float: 16 lanes (one zmm) with AVX-512; 8 lanes (one ymm) otherwise, so that an AVX2 build keeps
// its accumulators in registers. double keeps 8 lanes (two ymm without AVX-512): it is the test path.
#if defined(__AVX512F__)
template <>
struct Simd<float> {
    typedef float V __attribute__((vector_size(64)));
    typedef int32_t M __attribute__((vector_size(64)));
    typedef float H __attribute__((vector_size(32)));
    static constexpr int L = 16;
};
#else
template <>
struct Simd<float> {
    typedef float V __attribute__((vector_size(32)));
    typedef int32_t M __attribute__((vector_size(32)));
    typedef float H __attribute__((vector_size(16)));
    static constexpr int L = 8;
};
#endif
template <>
struct Simd<double> {
    typedef double V __attribute__((vector_size(64)));
    typedef int64_t M __attribute__((vector_size(64)));
    typedef double H __attribute__((vector_size(32)));
    static constexpr int L = 8;
};

template <typename M>
inline bool any(const M& m) {
#if defined(__AVX512F__)
    __m512i x;
    std::memcpy(&x, &m, 64);
    return _mm512_test_epi32_mask(x, x) != 0;
#elif defined(__AVX2__)
    __m256i a, b;
    std::memcpy(&a, &m, 32);
    if constexpr (sizeof(M) == 64) {
        std::memcpy(&b, reinterpret_cast<const char*>(&m) + 32, 32);
        a = _mm256_or_si256(a, b);
    }
    return !_mm256_testz_si256(a, a);
#else
    uint64_t u[sizeof(M) / 8];
    std::memcpy(u, &m, sizeof(M));
    uint64_t o = 0;
    for (unsigned k = 0; k < sizeof(M) / 8; ++k) o |= u[k];
    return o != 0;
#endif
}

// lane l of the mask -> bit l
inline uint32_t bitmask(const Simd<float>::M& m) {
#if defined(__AVX512DQ__)
    __m512i x;
    std::memcpy(&x, &m, 64);
    return uint32_t(_mm512_movepi32_mask(x));
#elif defined(__AVX2__)
    __m256 a, b;
    std::memcpy(&a, &m, 32);
    if constexpr (sizeof(m) == 32) {
        return uint32_t(_mm256_movemask_ps(a));
    } else {
        std::memcpy(&b, reinterpret_cast<const char*>(&m) + 32, 32);
        return uint32_t(_mm256_movemask_ps(a)) | (uint32_t(_mm256_movemask_ps(b)) << 8);
    }
#else
    uint32_t bits = 0;
    for (int l = 0; l < Simd<float>::L; ++l) bits |= uint32_t(m[l] != 0) << l;
    return bits;
#endif
}

inline uint32_t bitmask(const Simd<double>::M& m) {
#if defined(__AVX512DQ__)
    __m512i x;
    std::memcpy(&x, &m, 64);
    return uint32_t(_mm512_movepi64_mask(x));
#elif defined(__AVX2__)
    __m256d a, b;
    std::memcpy(&a, &m, 32);
    std::memcpy(&b, reinterpret_cast<const char*>(&m) + 32, 32);
    return uint32_t(_mm256_movemask_pd(a)) | (uint32_t(_mm256_movemask_pd(b)) << 4);
#else
    uint32_t bits = 0;
    for (int l = 0; l < 8; ++l) bits |= uint32_t(m[l] != 0) << l;
    return bits;
#endif
}

template <typename M>
inline bool all(const M& m) {  // every lane true (-1)
    return !any(~m);
}

template <typename T>
inline T hsum(const typename Simd<T>::V& v) {
    using H = typename Simd<T>::H;
    H lo, hi;
    std::memcpy(&lo, &v, sizeof(H));
    std::memcpy(&hi, reinterpret_cast<const char*>(&v) + sizeof(H), sizeof(H));
    const H s = lo + hi;
    T o[sizeof(H) / sizeof(T)];
    std::memcpy(o, &s, sizeof(H));
    if constexpr (sizeof(H) / sizeof(T) == 8) {
        return ((o[0] + o[4]) + (o[1] + o[5])) + ((o[2] + o[6]) + (o[3] + o[7]));
    } else {
        return (o[0] + o[2]) + (o[1] + o[3]);
    }
}

template <typename T>
inline typename Simd<T>::V vload(const T* p) {  // unaligned
    typename Simd<T>::V v;
    std::memcpy(&v, p, sizeof(v));
    return v;
}

template <typename T>
inline void vstore(T* p, const typename Simd<T>::V& v) {
    std::memcpy(p, &v, sizeof(v));
}

// lanes as a block `width` wide: the column (axis 0: l % width) or row (axis 1: l / width) of each lane
template <typename T>
inline typename Simd<T>::V lane_offsets(int width, int axis) {
    typename Simd<T>::V v;
    for (int l = 0; l < Simd<T>::L; ++l) v[l] = T(axis == 0 ? l % width : l / width);
    return v;
}


// lane-wise sqrt and floor (the compiler turns these loops into vsqrtps / vrndscaleps)
inline Simd<float>::V vsqrt(Simd<float>::V x) {
    Simd<float>::V r;
    for (int l = 0; l < Simd<float>::L; ++l) r[l] = std::sqrt(x[l]);
    return r;
}
inline Simd<double>::V vsqrt(Simd<double>::V x) {
    Simd<double>::V r;
    for (int l = 0; l < 8; ++l) r[l] = std::sqrt(x[l]);
    return r;
}
inline Simd<float>::V vfloor(Simd<float>::V x) {
    Simd<float>::V r;
    for (int l = 0; l < Simd<float>::L; ++l) r[l] = std::floor(x[l]);
    return r;
}
inline Simd<double>::V vfloor(Simd<double>::V x) {
    Simd<double>::V r;
    for (int l = 0; l < 8; ++l) r[l] = std::floor(x[l]);
    return r;
}
inline float vsqrt(float x) { return std::sqrt(x); }
inline double vsqrt(double x) { return std::sqrt(x); }
inline float vfloor(float x) { return std::floor(x); }
inline double vfloor(double x) { return std::floor(x); }

// ------------------------------------------------------------------------------------- lane masks
// K: a lane mask as the compositing step uses it. With AVX-512 it is a k-register (__mmask16 /
// __mmask8), so comparisons, selects and masked arithmetic stay in mask registers; otherwise it is the
// vector mask M of the GCC vector extensions (all bits set = true). The helpers below are the only
// place that knows which.
#if defined(__AVX512F__)
template <typename T>
struct Mask;
template <>
struct Mask<float> {
    using K = __mmask16;
};
template <>
struct Mask<double> {
    using K = __mmask8;
};
inline __mmask16 ge(Simd<float>::V a, Simd<float>::V b) { return _mm512_cmp_ps_mask(a, b, _CMP_GE_OQ); }
inline __mmask16 le(Simd<float>::V a, Simd<float>::V b) { return _mm512_cmp_ps_mask(a, b, _CMP_LE_OQ); }
inline __mmask16 gt(Simd<float>::V a, Simd<float>::V b) { return _mm512_cmp_ps_mask(a, b, _CMP_GT_OQ); }
inline __mmask8 ge(Simd<double>::V a, Simd<double>::V b) { return _mm512_cmp_pd_mask(a, b, _CMP_GE_OQ); }
inline __mmask8 le(Simd<double>::V a, Simd<double>::V b) { return _mm512_cmp_pd_mask(a, b, _CMP_LE_OQ); }
inline __mmask8 gt(Simd<double>::V a, Simd<double>::V b) { return _mm512_cmp_pd_mask(a, b, _CMP_GT_OQ); }
inline Simd<float>::V select(__mmask16 k, Simd<float>::V a, Simd<float>::V b) { return _mm512_mask_blend_ps(k, b, a); }
inline Simd<double>::V select(__mmask8 k, Simd<double>::V a, Simd<double>::V b) { return _mm512_mask_blend_pd(k, b, a); }
inline Simd<float>::V zero_unless(__mmask16 k, Simd<float>::V a) { return _mm512_maskz_mov_ps(k, a); }
inline Simd<double>::V zero_unless(__mmask8 k, Simd<double>::V a) { return _mm512_maskz_mov_pd(k, a); }
// m and (a op b), in one masked comparison
inline __mmask16 ge_m(__mmask16 m, Simd<float>::V a, Simd<float>::V b) { return _mm512_mask_cmp_ps_mask(m, a, b, _CMP_GE_OQ); }
inline __mmask16 le_m(__mmask16 m, Simd<float>::V a, Simd<float>::V b) { return _mm512_mask_cmp_ps_mask(m, a, b, _CMP_LE_OQ); }
inline __mmask8 ge_m(__mmask8 m, Simd<double>::V a, Simd<double>::V b) { return _mm512_mask_cmp_pd_mask(m, a, b, _CMP_GE_OQ); }
inline __mmask8 le_m(__mmask8 m, Simd<double>::V a, Simd<double>::V b) { return _mm512_mask_cmp_pd_mask(m, a, b, _CMP_LE_OQ); }
// a and not b, a or b (in mask registers: the compositing step's loop-carried `done` stays there)
inline __mmask16 kandn(__mmask16 a, __mmask16 b) { return _mm512_kandn(b, a); }
inline __mmask16 kor(__mmask16 a, __mmask16 b) { return _mm512_kor(a, b); }
#if defined(__AVX512DQ__)
inline __mmask8 kandn(__mmask8 a, __mmask8 b) { return _kandn_mask8(b, a); }
inline __mmask8 kor(__mmask8 a, __mmask8 b) { return _kor_mask8(a, b); }
#else
inline __mmask8 kandn(__mmask8 a, __mmask8 b) { return __mmask8(a & ~b); }
inline __mmask8 kor(__mmask8 a, __mmask8 b) { return __mmask8(a | b); }
#endif
// k ? min(a, b) : 0
inline Simd<float>::V min_or_zero(__mmask16 k, Simd<float>::V a, Simd<float>::V b) { return _mm512_maskz_min_ps(k, a, b); }
inline Simd<double>::V min_or_zero(__mmask8 k, Simd<double>::V a, Simd<double>::V b) { return _mm512_maskz_min_pd(k, a, b); }
template <typename K>
inline bool kany(K a) { return a != 0; }
inline bool kall(__mmask16 a) { return a == 0xffff; }
inline bool kall(__mmask8 a) { return a == 0xff; }
inline uint32_t kbits(__mmask16 a) { return a; }
inline uint32_t kbits(__mmask8 a) { return a; }
#else
template <typename T>
struct Mask {
    using K = typename Simd<T>::M;
};
template <typename V>
inline auto ge(V a, V b) { return a >= b; }
template <typename V>
inline auto le(V a, V b) { return a <= b; }
template <typename V>
inline auto gt(V a, V b) { return a > b; }
inline Simd<float>::V select(Simd<float>::M k, Simd<float>::V a, Simd<float>::V b) { return k ? a : b; }
inline Simd<double>::V select(Simd<double>::M k, Simd<double>::V a, Simd<double>::V b) { return k ? a : b; }
inline Simd<float>::V zero_unless(Simd<float>::M k, Simd<float>::V a) { return k ? a : Simd<float>::V{}; }
inline Simd<double>::V zero_unless(Simd<double>::M k, Simd<double>::V a) { return k ? a : Simd<double>::V{}; }
template <typename K, typename V>
inline K ge_m(K m, V a, V b) { return m & (a >= b); }
template <typename K, typename V>
inline K le_m(K m, V a, V b) { return m & (a <= b); }
template <typename K>
inline K kandn(K a, K b) { return a & ~b; }
template <typename K>
inline K kor(K a, K b) { return a | b; }
template <typename K, typename V>
inline V min_or_zero(K k, V a, V b) { return k ? (a < b ? a : b) : V{}; }
template <typename K>
inline bool kany(K a) { return any(a); }
template <typename K>
inline bool kall(K a) { return all(a); }
template <typename K>
inline uint32_t kbits(K a) { return bitmask(a); }
#endif

// 2^x for x <= 0.5 (any finite x; results below 2^-100 come out as 0 or tiny): rounding to the
// nearest integer n, then a polynomial in r = x - n in [-0.5, 0.5] fitted to 2^r in relative error
// (degree 6 in float: 9e-8; degree 11 in double: 3e-16), then the scale by 2^n.
inline Simd<float>::V vexp2(Simd<float>::V x) {
    using V = Simd<float>::V;
#if defined(__AVX512F__)
    x = _mm512_max_ps(x, _mm512_set1_ps(-100.0f));
    const V n = _mm512_roundscale_ps(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
#else
    x = x > -100.0f ? x : V{} - 100.0f;
    const float magic = 12582912.0f;  // 1.5 * 2^23
    const V n = (x + magic) - magic;
#endif
    const V r = x - n;
    V p = r * 1.5370704932138324e-4f + 1.3399848248809576e-3f;
    p = p * r + 9.618373587727547e-3f;
    p = p * r + 5.550329014658928e-2f;
    p = p * r + 2.4022647738456726e-1f;
    p = p * r + 6.931471824645996e-1f;
    p = p * r + 1.0f;
#if defined(__AVX512F__)
    return _mm512_scalef_ps(p, n);
#else
    using M = Simd<float>::M;
    const M ni = __builtin_convertvector(n, M);
    return p * (V)((ni + 127) << 23);
#endif
}

inline Simd<double>::V vexp2(Simd<double>::V x) {
    using V = Simd<double>::V;
#if defined(__AVX512F__)
    x = _mm512_max_pd(x, _mm512_set1_pd(-1000.0));
    const V n = _mm512_roundscale_pd(x, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
#else
    x = x > -1000.0 ? x : V{} - 1000.0;
    const double magic = 6755399441055744.0;  // 1.5 * 2^52
    const V n = (x + magic) - magic;
#endif
    const V r = x - n;
    V p = r * 4.4362654011576087e-10 + 7.0736764880825554e-09;
    p = p * r + 1.0178165522788208e-07;
    p = p * r + 1.321543552439982e-06;
    p = p * r + 1.5252733652020117e-05;
    p = p * r + 1.5403530457686035e-04;
    p = p * r + 1.3333558146501685e-03;
    p = p * r + 9.61812910759239e-03;
    p = p * r + 5.550410866482188e-02;
    p = p * r + 2.4022650695910153e-01;
    p = p * r + 6.931471805599455e-01;
    p = p * r + 1.0;
#if defined(__AVX512F__)
    return _mm512_scalef_pd(p, n);
#else
    using M = Simd<double>::M;
    const M ni = __builtin_convertvector(n, M);
    return p * (V)((ni + 1023) << 52);
#endif
}

}  // namespace simd
}  // namespace h2g

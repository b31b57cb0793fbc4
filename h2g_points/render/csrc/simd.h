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
template <>
struct Simd<float> {
    typedef float V __attribute__((vector_size(64)));
    typedef int32_t M __attribute__((vector_size(64)));
    typedef float H __attribute__((vector_size(32)));
    static constexpr int L = 16;
};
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
    std::memcpy(&b, reinterpret_cast<const char*>(&m) + 32, 32);
    const __m256i o = _mm256_or_si256(a, b);
    return !_mm256_testz_si256(o, o);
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
    std::memcpy(&b, reinterpret_cast<const char*>(&m) + 32, 32);
    return uint32_t(_mm256_movemask_ps(a)) | (uint32_t(_mm256_movemask_ps(b)) << 8);
#else
    uint32_t bits = 0;
    for (int l = 0; l < 16; ++l) bits |= uint32_t(m[l] != 0) << l;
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
    if constexpr (sizeof(T) == 4) {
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

// exp(x) for x in [-8, 0.5] (callers clamp): Cody-Waite reduction, then a polynomial; about 1.5 ulp
// in float (the Cephes expf polynomial) and 1e-16 relative in double (Taylor to degree 13).
inline Simd<float>::V vexp(Simd<float>::V x) {
    using V = Simd<float>::V;
    using M = Simd<float>::M;
    const float magic = 12582912.0f;  // 1.5 * 2^23: adding it rounds to an integer
    const V t = x * 1.44269504088896341f + magic;
    const V n = t - magic;
    const V r = x - n * 0.693359375f - n * -2.12194440e-4f;
    V p = r * 1.9875691500e-4f + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    const V y = p * r * r + r + 1.0f;
    const V mg = t * 0.0f + magic;
    const M e = ((M)t - (M)mg + 127) << 23;
    return y * (V)e;
}

inline Simd<double>::V vexp(Simd<double>::V x) {
    using V = Simd<double>::V;
    using M = Simd<double>::M;
    const double magic = 6755399441055744.0;  // 1.5 * 2^52
    const V t = x * 1.4426950408889634074 + magic;
    const V n = t - magic;
    const V r = x - n * 6.93145751953125e-1 - n * 1.42860682030941723212e-6;
    V p = r * (1.0 / 6227020800.0) + (1.0 / 479001600.0);
    p = p * r + (1.0 / 39916800.0);
    p = p * r + (1.0 / 3628800.0);
    p = p * r + (1.0 / 362880.0);
    p = p * r + (1.0 / 40320.0);
    p = p * r + (1.0 / 5040.0);
    p = p * r + (1.0 / 720.0);
    p = p * r + (1.0 / 120.0);
    p = p * r + (1.0 / 24.0);
    p = p * r + (1.0 / 6.0);
    p = p * r + 0.5;
    const V y = p * r * r + r + 1.0;
    const V mg = t * 0.0 + magic;
    const M e = ((M)t - (M)mg + 1023) << 52;
    return y * (V)e;
}

template <typename T>
inline typename Simd<T>::V lane_offsets() {
    typename Simd<T>::V v;
    for (int l = 0; l < Simd<T>::L; ++l) v[l] = T(l);
    return v;
}


// lane-wise sqrt and floor (the compiler turns these loops into vsqrtps / vrndscaleps)
inline Simd<float>::V vsqrt(Simd<float>::V x) {
    Simd<float>::V r;
    for (int l = 0; l < 16; ++l) r[l] = std::sqrt(x[l]);
    return r;
}
inline Simd<double>::V vsqrt(Simd<double>::V x) {
    Simd<double>::V r;
    for (int l = 0; l < 8; ++l) r[l] = std::sqrt(x[l]);
    return r;
}
inline Simd<float>::V vfloor(Simd<float>::V x) {
    Simd<float>::V r;
    for (int l = 0; l < 16; ++l) r[l] = std::floor(x[l]);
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

}  // namespace simd
}  // namespace h2g

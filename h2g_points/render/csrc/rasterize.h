// h2g_points C++ rasterisation core: paired forward/backward kernels over raw buffers (no torch).
//
// Shapes (row-major, contiguous): N splats, C channels, H x W image, K top-k.
// The specification is the pure-torch reference h2g_points/render/_torch_impl.py; the numbers below
// mirror h2g_points/render/_constants.py (a test compares them through constants()).
#pragma once
#include <cstdint>
#include <vector>

#ifdef H2G_HAVE_OPENMP
#include <omp.h>
#endif

namespace h2g {

constexpr int TILE = 16;                 // tile side (px)
constexpr double EPS2D = 0.3;            // EWA low-pass added to the 2D covariance diagonal (px^2)
constexpr double EXTENT_SIGMA = 3.0;     // footprint: bounding box of the 3-sigma ellipse
constexpr double ALPHA_MAX = 0.99;       // alpha = min(ALPHA_MAX, opacity * exp(-sigma))
constexpr double ALPHA_MIN = 1.0 / 255;  // smaller contributions are skipped
constexpr double T_MIN = 1e-4;           // stop before the splat that brings T to T_MIN or below
constexpr double FOV_CLAMP = 1.3;        // Jacobian x/z, y/z clamped to 1.3 x the half field of view

int num_threads();

// Camera constants, all in double (kernels cast them to their scalar type, as torch does).
struct Camera {
    double R[9];  // cam_from_world rotation, row-major
    double t[3];
    double fx, fy, cx, cy;
    int width, height;
    double near;
    double lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos;  // x/z in [-lim_x_neg, lim_x_pos]
    int tiles_x() const { return (width + TILE - 1) / TILE; }
    int tiles_y() const { return (height + TILE - 1) / TILE; }
};
Camera make_camera(const double* cam_from_world /*[4,4]*/, const double* K /*[3,3]*/, int width,
                   int height, double near);

// Input checks in one pass: counts[0..4] non-finite entries of means, quats, scales, opacities, values;
// counts[5] negative scales, counts[6] opacities outside [0, 1], counts[7] quaternions of zero norm.
template <typename T>
void check_splats(int64_t n, int channels, const T* means, const T* quats, const T* scales, const T* opacities,
                  const T* values, int64_t counts[8]);

// means [N,3], quats [N,4] (w,x,y,z, any norm > 0), scales [N,3]
// -> mean2d [N,2], conic [N,3] (A,B,C of the inverse 2D covariance), depth [N] (camera z),
//    rect [N,4] int32 tile rectangle x0,y0,x1,y1 (exclusive ends; all zero when culled)
template <typename T>
void project_fwd(int64_t n, const T* means, const T* quats, const T* scales, const Camera& cam,
                 T* mean2d, T* conic, T* depth, int32_t* rect, int threads);

// cotangents v_mean2d [N,2], v_conic [N,3], v_depth [N] -> v_means [N,3], v_quats [N,4], v_scales [N,3]
template <typename T>
void project_bwd(int64_t n, const T* means, const T* quats, const T* scales, const Camera& cam,
                 const int32_t* rect, const T* v_mean2d, const T* v_conic, const T* v_depth,
                 T* v_means, T* v_quats, T* v_scales, int threads);

// Tile lists: splat ids of tile t are ids[offsets[t] .. offsets[t+1]), in (depth, id) order.
template <typename T>
void bin_tiles(int64_t n, const T* depth, const int32_t* rect, int tiles_x, int tiles_y, int threads,
               std::vector<int64_t>& offsets, std::vector<int32_t>& ids);

template <typename T>
struct RasterIn {
    int64_t n;
    int channels;
    int width, height;
    const T* mean2d;    // [N,2]
    const T* conic;     // [N,3]
    const T* depth;     // [N]
    const T* opacity;   // [N]
    const T* values;    // [N,C]
    const int64_t* offsets;  // [tiles+1]
    const int32_t* ids;      // [I]
};

// -> color [H,W,C], t_final [H,W], depth_sum [H,W], n_contrib [H,W] (1 + position in the tile list
//    of the last contributor, 0 if none); with top_k = K > 0: top_ids [H,W,K] (-1 padding) and
//    top_w [H,W,K] (decreasing, 0 padding)
template <typename T>
void rasterize_fwd(const RasterIn<T>& in, T* color, T* t_final, T* depth_sum, int32_t* n_contrib,
                   int top_k, int64_t* top_ids, T* top_w, int threads);

// cotangents v_color [H,W,C], v_t_final [H,W], v_depth_sum [H,W]
// -> v_mean2d [N,2], v_conic [N,3], v_opacity [N], v_values [N,C], v_depth [N]
template <typename T>
void rasterize_bwd(const RasterIn<T>& in, const T* t_final, const int32_t* n_contrib, const T* v_color,
                   const T* v_t_final, const T* v_depth_sum, T* v_mean2d, T* v_conic, T* v_opacity,
                   T* v_values, T* v_depth, int threads);

}  // namespace h2g

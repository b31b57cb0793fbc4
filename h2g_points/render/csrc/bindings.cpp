// pybind11 bindings of the rasterisation core: numpy arrays in and out, no torch.
// Every kernel exists for float32 and float64 (overloads; arrays are never converted silently).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <stdexcept>
#include <string>

#include "rasterize.h"

namespace py = pybind11;
using namespace h2g;

namespace {

template <typename T>
using Arr = py::array_t<T, py::array::c_style>;

template <typename A>
void check(const A& a, std::initializer_list<py::ssize_t> shape, const char* name) {
    std::string want = "[", got = "[";
    bool ok = a.ndim() == py::ssize_t(shape.size());
    int d = 0;
    for (py::ssize_t s : shape) {
        want += (d ? ", " : "") + (s < 0 ? std::string("*") : std::to_string(s));
        if (ok && s >= 0 && a.shape(d) != s) ok = false;
        ++d;
    }
    for (int k = 0; k < a.ndim(); ++k) got += (k ? ", " : "") + std::to_string(a.shape(k));
    if (!ok) throw std::invalid_argument(std::string("_core: ") + name + " must be " + want + "], got " + got + "]");
}

Camera camera(const Arr<double>& vm, const Arr<double>& K, int width, int height, double near) {
    check(vm, {4, 4}, "cam_from_world");
    check(K, {3, 3}, "K");
    if (width <= 0 || height <= 0) throw std::invalid_argument("_core: width and height must be > 0");
    return make_camera(vm.data(), K.data(), width, height, near);
}

template <typename T>
py::array_t<int64_t> check_splats_py(const Arr<T>& means, const Arr<T>& quats, const Arr<T>& scales,
                                     const Arr<T>& opacities, const Arr<T>& values) {
    const py::ssize_t n = means.shape(0);
    check(means, {n, 3}, "means");
    check(quats, {n, 4}, "quats");
    check(scales, {n, 3}, "scales");
    check(opacities, {n}, "opacities");
    check(values, {n, -1}, "values");
    py::array_t<int64_t> counts(8);
    {
        py::gil_scoped_release nogil;
        check_splats<T>(n, int(values.shape(1)), means.data(), quats.data(), scales.data(), opacities.data(),
                        values.data(), counts.mutable_data());
    }
    return counts;
}

template <typename T>
py::tuple project_fwd_py(const Arr<T>& means, const Arr<T>& quats, const Arr<T>& scales, const Arr<double>& vm,
                         const Arr<double>& K, int width, int height, double near, int threads) {
    const py::ssize_t n = means.shape(0);
    check(means, {n, 3}, "means");
    check(quats, {n, 4}, "quats");
    check(scales, {n, 3}, "scales");
    const Camera cam = camera(vm, K, width, height, near);
    Arr<T> mean2d({n, py::ssize_t(2)}), conic({n, py::ssize_t(3)}), depth(n);
    Arr<int32_t> rect({n, py::ssize_t(4)});
    {
        py::gil_scoped_release nogil;
        project_fwd<T>(n, means.data(), quats.data(), scales.data(), cam, mean2d.mutable_data(),
                       conic.mutable_data(), depth.mutable_data(), rect.mutable_data(), threads);
    }
    return py::make_tuple(mean2d, conic, depth, rect);
}

template <typename T>
py::tuple project_bwd_py(const Arr<T>& means, const Arr<T>& quats, const Arr<T>& scales, const Arr<double>& vm,
                         const Arr<double>& K, int width, int height, double near, const Arr<int32_t>& rect,
                         const Arr<T>& v_mean2d, const Arr<T>& v_conic, const Arr<T>& v_depth, int threads) {
    const py::ssize_t n = means.shape(0);
    check(means, {n, 3}, "means");
    check(quats, {n, 4}, "quats");
    check(scales, {n, 3}, "scales");
    check(rect, {n, 4}, "rect");
    check(v_mean2d, {n, 2}, "v_mean2d");
    check(v_conic, {n, 3}, "v_conic");
    check(v_depth, {n}, "v_depth");
    const Camera cam = camera(vm, K, width, height, near);
    Arr<T> v_means({n, py::ssize_t(3)}), v_quats({n, py::ssize_t(4)}), v_scales({n, py::ssize_t(3)});
    {
        py::gil_scoped_release nogil;
        project_bwd<T>(n, means.data(), quats.data(), scales.data(), cam, rect.data(), v_mean2d.data(),
                       v_conic.data(), v_depth.data(), v_means.mutable_data(), v_quats.mutable_data(),
                       v_scales.mutable_data(), threads);
    }
    return py::make_tuple(v_means, v_quats, v_scales);
}

template <typename T>
RasterIn<T> raster_in(const Arr<T>& mean2d, const Arr<T>& conic, const Arr<T>& depth, const Arr<T>& opacity,
                      const Arr<T>& values, int width, int height) {
    const py::ssize_t n = mean2d.shape(0);
    check(mean2d, {n, 2}, "mean2d");
    check(conic, {n, 3}, "conic");
    check(depth, {n}, "depth");
    check(opacity, {n}, "opacities");
    check(values, {n, -1}, "values");
    if (values.shape(1) < 1) throw std::invalid_argument("_core: values must have C >= 1 channels");
    if (width <= 0 || height <= 0) throw std::invalid_argument("_core: width and height must be > 0");
    RasterIn<T> in{};
    in.n = n;
    in.channels = int(values.shape(1));
    in.width = width;
    in.height = height;
    in.mean2d = mean2d.data();
    in.conic = conic.data();
    in.depth = depth.data();
    in.opacity = opacity.data();
    in.values = values.data();
    return in;
}

template <typename T>
py::tuple rasterize_fwd_py(const Arr<T>& mean2d, const Arr<T>& conic, const Arr<T>& depth, const Arr<T>& opacity,
                           const Arr<T>& values, const Arr<int32_t>& rect, int width, int height, int top_k,
                           int threads) {
    RasterIn<T> in = raster_in(mean2d, conic, depth, opacity, values, width, height);
    check(rect, {py::ssize_t(in.n), 4}, "rect");
    if (top_k < 0) throw std::invalid_argument("_core: top_k must be >= 0");
    const py::ssize_t H = height, W = width, C = in.channels, K = top_k;
    const int tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
    Arr<T> color({H, W, C}), t_final({H, W}), depth_sum({H, W}), top_w({H, W, K});
    Arr<int32_t> n_contrib({H, W});
    Arr<int64_t> top_ids({H, W, K});
    std::vector<int64_t> offsets;
    std::vector<int32_t> ids;
    {
        py::gil_scoped_release nogil;
        bin_tiles<T>(in.n, in.depth, rect.data(), tiles_x, tiles_y, threads, offsets, ids);
        in.offsets = offsets.data();
        in.ids = ids.data();
        rasterize_fwd<T>(in, color.mutable_data(), t_final.mutable_data(), depth_sum.mutable_data(),
                         n_contrib.mutable_data(), top_k, top_ids.mutable_data(), top_w.mutable_data(), threads);
    }
    Arr<int64_t> offsets_np(py::ssize_t(offsets.size()));
    Arr<int32_t> ids_np(py::ssize_t(ids.size()));
    std::copy(offsets.begin(), offsets.end(), offsets_np.mutable_data());
    std::copy(ids.begin(), ids.end(), ids_np.mutable_data());
    return py::make_tuple(color, t_final, depth_sum, n_contrib, offsets_np, ids_np, top_ids, top_w);
}

template <typename T>
py::tuple rasterize_bwd_py(const Arr<T>& mean2d, const Arr<T>& conic, const Arr<T>& depth, const Arr<T>& opacity,
                           const Arr<T>& values, const Arr<int64_t>& offsets, const Arr<int32_t>& ids,
                           const Arr<T>& t_final, const Arr<int32_t>& n_contrib, const Arr<T>& v_color,
                           const Arr<T>& v_t_final, const Arr<T>& v_depth_sum, int width, int height, int threads) {
    RasterIn<T> in = raster_in(mean2d, conic, depth, opacity, values, width, height);
    const py::ssize_t H = height, W = width, C = in.channels, n = in.n;
    const int tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
    check(offsets, {py::ssize_t(tiles_x) * tiles_y + 1}, "offsets");
    check(ids, {-1}, "ids");
    check(t_final, {H, W}, "t_final");
    check(n_contrib, {H, W}, "n_contrib");
    check(v_color, {H, W, C}, "v_color");
    check(v_t_final, {H, W}, "v_t_final");
    check(v_depth_sum, {H, W}, "v_depth_sum");
    in.offsets = offsets.data();
    in.ids = ids.data();
    Arr<T> v_mean2d({n, py::ssize_t(2)}), v_conic({n, py::ssize_t(3)}), v_opacity(n), v_values({n, C}), v_depth(n);
    {
        py::gil_scoped_release nogil;
        rasterize_bwd<T>(in, t_final.data(), n_contrib.data(), v_color.data(), v_t_final.data(),
                         v_depth_sum.data(), v_mean2d.mutable_data(), v_conic.mutable_data(),
                         v_opacity.mutable_data(), v_values.mutable_data(), v_depth.mutable_data(), threads);
    }
    return py::make_tuple(v_mean2d, v_conic, v_opacity, v_values, v_depth);
}

template <typename T>
void define(py::module_& m) {
    m.def("check_splats", &check_splats_py<T>, py::arg("means").noconvert(), py::arg("quats").noconvert(),
          py::arg("scales").noconvert(), py::arg("opacities").noconvert(), py::arg("values").noconvert(),
          "-> int64 [8]: non-finite counts of means, quats, scales, opacities, values; negative scales; "
          "opacities outside [0, 1]; zero-norm quats");
    m.def("project_fwd", &project_fwd_py<T>, py::arg("means").noconvert(), py::arg("quats").noconvert(),
          py::arg("scales").noconvert(), py::arg("cam_from_world"), py::arg("K"), py::arg("width"),
          py::arg("height"), py::arg("near"), py::arg("threads"),
          "-> mean2d [N,2], conic [N,3], depth [N], rect [N,4] int32");
    m.def("project_bwd", &project_bwd_py<T>, py::arg("means").noconvert(), py::arg("quats").noconvert(),
          py::arg("scales").noconvert(), py::arg("cam_from_world"), py::arg("K"), py::arg("width"),
          py::arg("height"), py::arg("near"), py::arg("rect").noconvert(), py::arg("v_mean2d").noconvert(),
          py::arg("v_conic").noconvert(), py::arg("v_depth").noconvert(), py::arg("threads"),
          "-> v_means [N,3], v_quats [N,4], v_scales [N,3]");
    m.def("rasterize_fwd", &rasterize_fwd_py<T>, py::arg("mean2d").noconvert(), py::arg("conic").noconvert(),
          py::arg("depth").noconvert(), py::arg("opacities").noconvert(), py::arg("values").noconvert(),
          py::arg("rect").noconvert(), py::arg("width"), py::arg("height"), py::arg("top_k"), py::arg("threads"),
          "-> color [H,W,C], t_final [H,W], depth_sum [H,W], n_contrib [H,W] int32, offsets [tiles+1] int64, "
          "ids [I] int32, top_ids [H,W,K] int64, top_w [H,W,K]");
    m.def("rasterize_bwd", &rasterize_bwd_py<T>, py::arg("mean2d").noconvert(), py::arg("conic").noconvert(),
          py::arg("depth").noconvert(), py::arg("opacities").noconvert(), py::arg("values").noconvert(),
          py::arg("offsets").noconvert(), py::arg("ids").noconvert(), py::arg("t_final").noconvert(),
          py::arg("n_contrib").noconvert(), py::arg("v_color").noconvert(), py::arg("v_t_final").noconvert(),
          py::arg("v_depth_sum").noconvert(), py::arg("width"), py::arg("height"), py::arg("threads"),
          "-> v_mean2d [N,2], v_conic [N,3], v_opacities [N], v_values [N,C], v_depth [N]");
}

}  // namespace

PYBIND11_MODULE(_core, m) {
    m.doc() = "h2g_points C++ rasterisation core (raw buffers, OpenMP, no torch)";
    m.def("num_threads", &h2g::num_threads, "OpenMP threads the core uses by default");
    m.def("constants", []() {
        py::dict d;
        d["TILE"] = TILE;
        d["EPS2D"] = EPS2D;
        d["EXTENT_SIGMA"] = EXTENT_SIGMA;
        d["ALPHA_MAX"] = ALPHA_MAX;
        d["ALPHA_MIN"] = ALPHA_MIN;
        d["T_MIN"] = T_MIN;
        d["FOV_CLAMP"] = FOV_CLAMP;
        return d;
    });
    define<float>(m);
    define<double>(m);
}

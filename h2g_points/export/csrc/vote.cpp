// h2g_points.export._export_core: the per-pixel label vote of render-levels and the pixel query
// (h2g_points.export.pixel_labels.vote_labels; its numpy code is the fallback and the specification).
//
// Per pixel, coarse to fine: among the top-K contributors still eligible (level 0: those with an id),
// the label with the largest summed weight wins; ties go to the label whose first contributor comes
// first; contributors without a label (-1) do not vote. At the next level only the contributors
// inside the chosen group vote. Sums run in contributor order in double precision.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstdint>
#include <stdexcept>
#include <vector>

namespace py = pybind11;

template <typename I, typename W, typename L>
static void vote_impl(const I* ids, const W* w, const L* labels, int64_t P, int64_t K, int64_t N,
                      int64_t n_levels, int32_t* out) {
#ifdef H2G_HAVE_OPENMP
#pragma omp parallel
#endif
  {
    std::vector<int64_t> slot_label(K);
    std::vector<double> slot_sum(K);
    std::vector<int64_t> lab(K);
    std::vector<char> eligible(K);
#ifdef H2G_HAVE_OPENMP
#pragma omp for schedule(static)
#endif
    for (int64_t p = 0; p < P; ++p) {
      const I* id = ids + p * K;
      const W* wp = w + p * K;
      int32_t* o = out + p * n_levels;
      for (int64_t j = 0; j < K; ++j) eligible[j] = id[j] >= 0;
      for (int64_t lvl = 0; lvl < n_levels; ++lvl) {
        int64_t n_slots = 0;
        for (int64_t j = 0; j < K; ++j) {
          lab[j] = eligible[j] ? static_cast<int64_t>(labels[static_cast<int64_t>(id[j]) * n_levels + lvl]) : -1;
          if (lab[j] < 0) continue;
          int64_t s = 0;
          while (s < n_slots && slot_label[s] != lab[j]) ++s;
          if (s == n_slots) {
            slot_label[s] = lab[j];
            slot_sum[s] = 0.0;
            ++n_slots;
          }
          slot_sum[s] += static_cast<double>(wp[j]);
        }
        int64_t pick = -1;
        double best = 0.0;
        for (int64_t s = 0; s < n_slots; ++s) {
          if (pick < 0 || slot_sum[s] > best) {
            pick = slot_label[s];
            best = slot_sum[s];
          }
        }
        o[lvl] = static_cast<int32_t>(pick);
        for (int64_t j = 0; j < K; ++j) eligible[j] = eligible[j] && lab[j] == pick;
      }
    }
  }
}

template <typename I, typename W, typename L>
static py::array_t<int32_t> vote_typed(py::array_t<I, py::array::c_style> ids, py::array_t<W, py::array::c_style> w,
                                       py::array_t<L, py::array::c_style> labels) {
  if (ids.ndim() != 2 || w.ndim() != 2 || labels.ndim() != 2) throw std::invalid_argument("vote: expected 2-D arrays");
  const int64_t P = ids.shape(0), K = ids.shape(1), N = labels.shape(0), n_levels = labels.shape(1);
  if (w.shape(0) != P || w.shape(1) != K) throw std::invalid_argument("vote: ids and weights must have one shape");
  const I* ip = ids.data();
  for (int64_t i = 0; i < P * K; ++i)
    if (ip[i] >= static_cast<I>(N)) throw std::invalid_argument("vote: a contributor id is past the last splat");
  py::array_t<int32_t> out({P, n_levels});
  {
    py::gil_scoped_release release;
    vote_impl(ip, w.data(), labels.data(), P, K, N, n_levels, out.mutable_data());
  }
  return out;
}

PYBIND11_MODULE(_export_core, m) {
  m.doc() = "render-levels' per-pixel label vote (h2g_points.export.pixel_labels.vote_labels)";
  m.def("vote_i64_f64_i32", &vote_typed<int64_t, double, int32_t>);
  m.def("vote_i64_f32_i32", &vote_typed<int64_t, float, int32_t>);
  m.def("vote_i32_f32_i32", &vote_typed<int32_t, float, int32_t>);
  m.def("vote_i32_f64_i32", &vote_typed<int32_t, double, int32_t>);
}

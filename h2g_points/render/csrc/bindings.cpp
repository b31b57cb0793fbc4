#include <pybind11/pybind11.h>
#include "rasterize.h"

namespace py = pybind11;

PYBIND11_MODULE(_core, m) {
    m.doc() = "h2g_points C++ rasterisation core (raw buffers, no torch)";
    m.def("num_threads", &h2g::num_threads, "OpenMP threads the core uses");
}

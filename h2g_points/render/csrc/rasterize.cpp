// C++ rasterisation core. The kernels are added by the rasteriser issue (#3);
// this translation unit exists so that the package build is wired from the start.
#include "rasterize.h"

namespace h2g {
int num_threads() {
#ifdef H2G_HAVE_OPENMP
    return omp_get_max_threads();
#else
    return 1;
#endif
}
}  // namespace h2g

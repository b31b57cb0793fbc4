#pragma once
#ifdef H2G_HAVE_OPENMP
#include <omp.h>
#endif

namespace h2g {
int num_threads();
}  // namespace h2g

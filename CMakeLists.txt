cmake_minimum_required(VERSION 3.18)
project(h2g_points_core LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)
find_package(OpenMP)

# h2g_points.render._core: the rasteriser; h2g_points.train._grouping_core: the grouping stage's
# kernels (optional at run time: torch fallbacks exist, but they are slower)
pybind11_add_module(_core MODULE
  h2g_points/render/csrc/bindings.cpp
  h2g_points/render/csrc/project.cpp
  h2g_points/render/csrc/rasterize.cpp)
target_include_directories(_core PRIVATE h2g_points/render/csrc)
pybind11_add_module(_grouping_core MODULE h2g_points/train/csrc/grouping.cpp)
target_include_directories(_grouping_core PRIVATE h2g_points/render/csrc)  # simd.h
# h2g_points.utils._hdbscan_core: HDBSCAN's dense single-linkage tree for the evaluation's group
# recall (optional at run time: a numpy fallback computes the same bits, more slowly)
pybind11_add_module(_hdbscan_core MODULE h2g_points/utils/csrc/hdbscan_core.cpp)
# h2g_points.train._colour_core: the colour stage's SSIM (optional at run time: a torch fallback exists)
pybind11_add_module(_colour_core MODULE h2g_points/train/csrc/ssim.cpp)
# h2g_points.export._export_core: render-levels' per-pixel label vote (optional: a numpy fallback)
pybind11_add_module(_export_core MODULE h2g_points/export/csrc/vote.cpp)

option(H2G_NATIVE "Build the cores with -march=native" ON)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  # -mavx2/-mfma only when the build machine supports them; portable default otherwise
  include(CheckCXXCompilerFlag)
  check_cxx_compiler_flag("-march=native" H2G_HAS_MARCH_NATIVE)
endif()
foreach(target _core _grouping_core _hdbscan_core _colour_core _export_core)
  if(OpenMP_CXX_FOUND)
    target_link_libraries(${target} PRIVATE OpenMP::OpenMP_CXX)
    target_compile_definitions(${target} PRIVATE H2G_HAVE_OPENMP=1)
  endif()
  if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
    if(H2G_NATIVE AND H2G_HAS_MARCH_NATIVE)
      target_compile_options(${target} PRIVATE -march=native)
    endif()
    # no errno and no FP traps (never used): lets the compiler vectorise sqrt, floor and selects
    target_compile_options(${target} PRIVATE -O3 -fno-math-errno -fno-trapping-math)
  endif()
endforeach()
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  # the same roundings as numpy's separate multiplies and adds (bit-for-bit equality is tested)
  target_compile_options(_hdbscan_core PRIVATE -ffp-contract=off)
endif()

install(TARGETS _core LIBRARY DESTINATION h2g_points/render)
install(TARGETS _grouping_core _colour_core LIBRARY DESTINATION h2g_points/train)
install(TARGETS _hdbscan_core LIBRARY DESTINATION h2g_points/utils)
install(TARGETS _export_core LIBRARY DESTINATION h2g_points/export)

cmake_minimum_required(VERSION 3.18)
project(h2g_points_core LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)
find_package(OpenMP)

pybind11_add_module(_core MODULE
  h2g_points/render/csrc/bindings.cpp
  h2g_points/render/csrc/project.cpp
  h2g_points/render/csrc/rasterize.cpp)
target_include_directories(_core PRIVATE h2g_points/render/csrc)
if(OpenMP_CXX_FOUND)
  target_link_libraries(_core PRIVATE OpenMP::OpenMP_CXX)
  target_compile_definitions(_core PRIVATE H2G_HAVE_OPENMP=1)
endif()
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  # -mavx2/-mfma only when the build machine supports them; portable default otherwise
  include(CheckCXXCompilerFlag)
  check_cxx_compiler_flag("-march=native" H2G_HAS_MARCH_NATIVE)
  option(H2G_NATIVE "Build the core with -march=native" ON)
  if(H2G_NATIVE AND H2G_HAS_MARCH_NATIVE)
    target_compile_options(_core PRIVATE -march=native)
  endif()
  # no errno and no FP traps (never used): lets the compiler vectorise sqrt, floor and selects
  target_compile_options(_core PRIVATE -O3 -fno-math-errno -fno-trapping-math)
endif()

install(TARGETS _core LIBRARY DESTINATION h2g_points/render)

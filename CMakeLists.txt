# The fused CPU shading kernel (csrc/shade.cc), an XLA FFI handler that diffenv.kernel loads with
# ctypes. Built by scikit-build-core on `pip install`; the XLA FFI headers come with jaxlib.
cmake_minimum_required(VERSION 3.19)
project(diffenv_kernels LANGUAGES CXX)

# The library is built on the machine that runs it (pip install from source), so by default it
# uses that CPU's instructions, as XLA's CPU backend does for its own code: with FMA, both contract
# a*b + c into fused multiply-adds, and so round alike. DIFFENV_NATIVE=OFF builds a portable library.
# A library moved to a CPU without those instructions is refused at load (DiffenvCpuSupported).
option(DIFFENV_NATIVE "Compile for the building machine's CPU (-march=native)" ON)

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c "import jax.ffi; print(jax.ffi.include_dir())"
  OUTPUT_VARIABLE XLA_FFI_INCLUDE OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)

add_library(diffenv_kernels SHARED csrc/shade.cc)
# Named .so on every platform (diffenv.kernel looks for libdiffenv_kernels.so beside the package).
set_target_properties(diffenv_kernels PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON SUFFIX ".so")
target_include_directories(diffenv_kernels SYSTEM PRIVATE "${XLA_FFI_INCLUDE}")
# No fast-math: the reference's IEEE semantics (NaN, infinity, signed zero, no reassociation).
target_compile_options(diffenv_kernels PRIVATE -O3 -fno-math-errno -ffp-contract=fast)
include(CheckCXXCompilerFlag)
check_cxx_compiler_flag(-march=native DIFFENV_HAS_MARCH_NATIVE)
if(DIFFENV_NATIVE AND DIFFENV_HAS_MARCH_NATIVE)
  target_compile_options(diffenv_kernels PRIVATE -march=native)
endif()
install(TARGETS diffenv_kernels LIBRARY DESTINATION diffenv)

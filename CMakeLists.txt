# The fused CPU shading kernel (csrc/shade.cc), an XLA FFI handler loaded by diffenv.kernel with
# ctypes. Built by scikit-build-core on `pip install`; the XLA FFI headers come with jaxlib.
cmake_minimum_required(VERSION 3.18)
project(diffenv_kernels LANGUAGES CXX)

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c "import jax.ffi; print(jax.ffi.include_dir())"
  OUTPUT_VARIABLE XLA_FFI_INCLUDE OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)

add_library(diffenv_kernels SHARED csrc/shade.cc)
set_target_properties(diffenv_kernels PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_include_directories(diffenv_kernels SYSTEM PRIVATE "${XLA_FFI_INCLUDE}")
# Same rounding as the pure-JAX reference: no contraction of a*b + c into a fused multiply-add, no
# fast-math reassociation. No -march=native, so a built wheel runs on any x86-64 / aarch64 CPU.
target_compile_options(diffenv_kernels PRIVATE -O3 -march=native -ffp-contract=fast -fno-math-errno)
install(TARGETS diffenv_kernels LIBRARY DESTINATION diffenv)

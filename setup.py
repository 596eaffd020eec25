"""The native CPU kernel of the search (lmtcfe_jax/csrc/target_search.c), built
twice: lmtcfe_jax._native for any x86-64 or other CPU, and lmtcfe_jax._native_avx2 with
AVX2 and FMA (loaded where the CPU has them; side by side 1.4x faster). Everything else is
in pyproject.toml. Both optional: where one cannot be compiled the package installs
without it, and without either explain() runs its pure-JAX search."""

from setuptools import Extension, setup

SOURCE = ["lmtcfe_jax/csrc/target_search.c"]
HEADERS = ["lmtcfe_jax/csrc/xla_ffi.h"]
FLAGS = ["-O3", "-std=c11", "-Wno-psabi"]   # (the vector helpers are internal: no ABI crosses)

setup(ext_modules=[
    Extension("lmtcfe_jax._native", SOURCE, depends=HEADERS, extra_compile_args=FLAGS, extra_link_args=["-pthread"],
              optional=True),
    Extension("lmtcfe_jax._native_avx2", SOURCE, depends=HEADERS, extra_compile_args=FLAGS + ["-mavx2", "-mfma"],
              extra_link_args=["-pthread"], optional=True),
])

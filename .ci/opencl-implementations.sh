#!/usr/bin/env bash
# OpenCL implementations from Debian, for the product and the test matrix
# (tests/test_opencl_matrix.py):
# - Debian's PoCL (libpocl2 + pocl-opencl-icd), registered in /etc/OpenCL/vendors: a CPU runtime
#   that knows CPUs newer than the PyPI PoCL's LLVM 14 (AMD Zen 5, where the PyPI PoCL cannot
#   build any kernel); the device probe (cpi_cl/opencl/probe.py) ranks it against the others;
# - Mesa rusticl on llvmpipe (mesa-opencl-icd), libraries only: dpkg leaves out its ICD files
#   (its clover platform has no CPU device and rusticl needs RUSTICL_ENABLE), and the matrix
#   writes its own ICD files into a private OCL_ICD_VENDORS folder.
# Intel's CPU runtime comes from PyPI (the `intel` extra of pyproject.toml) and is shown to the
# ICD loader by cpi_cl/opencl/runtime.py. Installed when missing and we are root; otherwise the
# matrix cells are skipped with a printed reason.
set -u
libdir=/usr/lib/$(uname -m)-linux-gnu
export DEBIAN_FRONTEND=noninteractive
if [ "$(id -u)" -ne 0 ]; then
  [ -e /etc/OpenCL/vendors/pocl.icd ] && [ -e "$libdir/libRusticlOpenCL.so.1" ] \
    || echo "opencl-implementations: not root; Debian's PoCL or rusticl missing" \
            "(their matrix cells are skipped)"
  exit 0
fi
updated=0
update() { [ $updated -eq 1 ] || { apt-get update -qq >/dev/null || true; updated=1; }; }
if [ ! -e /etc/OpenCL/vendors/pocl.icd ] || [ ! -e "$libdir/libpocl.so.2" ]; then
  echo "opencl-implementations: installing Debian's PoCL (pocl-opencl-icd, registered)"
  update
  apt-get install -y -qq --no-install-recommends libpocl2 pocl-opencl-icd >/dev/null \
    || echo "opencl-implementations: could not install pocl-opencl-icd"
fi
if [ ! -e "$libdir/libRusticlOpenCL.so.1" ]; then
  echo "opencl-implementations: installing mesa-opencl-icd (libraries only, no ICD registration)"
  update
  apt-get install -y -qq --no-install-recommends \
    -o 'DPkg::Options::=--path-exclude=/etc/OpenCL/vendors/*' mesa-opencl-icd >/dev/null \
    || echo "opencl-implementations: could not install mesa-opencl-icd"
fi
exit 0

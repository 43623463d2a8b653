#!/usr/bin/env bash
# OpenCL implementations of the test matrix (tests/test_opencl_matrix.py) from Debian:
# Debian's PoCL (libpocl2) and Mesa rusticl, run on llvmpipe (mesa-opencl-icd). Only their
# libraries are installed: dpkg leaves out their ICD files (/etc/OpenCL/vendors/*), so the
# system-wide OpenCL platform list that every other program and test sees stays as it was; the
# matrix writes its own ICD files into a private OCL_ICD_VENDORS folder. Intel's CPU runtime
# comes from PyPI (the `intel` extra of pyproject.toml). Installed when missing and we are root;
# otherwise the matrix cells are skipped with a printed reason.
set -u
libdir=/usr/lib/$(uname -m)-linux-gnu
need=()
[ -e "$libdir/libpocl.so.2" ] || need+=(libpocl2)
[ -e "$libdir/libRusticlOpenCL.so.1" ] || need+=(mesa-opencl-icd)
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" -ne 0 ]; then
  echo "opencl-implementations: not root; missing ${need[*]} (their matrix cells are skipped)"
  exit 0
fi
echo "opencl-implementations: installing ${need[*]} (libraries only, no ICD registration)"
export DEBIAN_FRONTEND=noninteractive
{ apt-get update -qq >/dev/null || true; } && apt-get install -y -qq --no-install-recommends \
  -o 'DPkg::Options::=--path-exclude=/etc/OpenCL/vendors/*' "${need[@]}" >/dev/null \
  || echo "opencl-implementations: could not install ${need[*]}"
exit 0

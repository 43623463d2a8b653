#!/usr/bin/env bash
# System tools the tests use (Debian packages): oclgrind checks the kernels for out-of-bounds
# accesses and races; chromium is the headless browser that the service's web-page test drives.
# Installed when missing and we are root; otherwise the tests that need them are skipped with a
# printed reason.
set -u
# OpenCL implementations of the test matrix (own script: libraries only, no ICD registration)
bash "$(dirname "$0")/opencl-implementations.sh"
need=()
command -v oclgrind >/dev/null 2>&1 || need+=(oclgrind)
[ -x /usr/bin/chromium ] || need+=(chromium)
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" -ne 0 ]; then
  echo "system-deps: not root; missing ${need[*]} (tests needing them will be skipped)"
  exit 0
fi
echo "system-deps: installing ${need[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null && apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null \
  || echo "system-deps: could not install ${need[*]}"
exit 0

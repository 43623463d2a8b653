#!/usr/bin/env bash
# System tools the tests use (Debian packages): oclgrind checks the kernels for out-of-bounds
# accesses and races; chromium is the headless browser that the service's web-page test drives.
# Installed when missing and we are root; otherwise the tests that need them are skipped with a
# printed reason.
set -u
# OpenCL implementations of the test matrix (own script: libraries only, no ICD registration)
bash "$(dirname "$0")/opencl-implementations.sh"
# SLURM for the real-SLURM batch tests (tests/slurm_fixtures.py: munged, slurmctld and slurmd in
# a loopback-only network namespace; ip and ss from iproute2): own block, own apt-get run
slurm_need=()
slurm_has() { PATH="$PATH:/usr/sbin:/sbin" command -v "$1" >/dev/null 2>&1; }
{ slurm_has slurmd && slurm_has slurmctld && slurm_has sbatch; } || slurm_need+=(slurm-wlm)
slurm_has munged || slurm_need+=(munge)
{ slurm_has ip && slurm_has ss; } || slurm_need+=(iproute2)
if [ ${#slurm_need[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "system-deps: not root; missing ${slurm_need[*]} (the real-SLURM tests will be skipped)"
  else
    echo "system-deps: installing ${slurm_need[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null \
      && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${slurm_need[@]}" >/dev/null \
      || echo "system-deps: could not install ${slurm_need[*]}"
  fi
fi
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

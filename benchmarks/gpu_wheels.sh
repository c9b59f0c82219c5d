#!/usr/bin/env bash
# Fill .whl/ with what benchmarks/run_gpu.sh installs on the GPU machine (which has no PyPI).
#
#   bash benchmarks/gpu_wheels.sh     # here, where pip can reach PyPI; then carry [".whl"]
#
# The GPU image runs Python 3.12 and already has jax; these are the project's other runtime
# dependencies at the versions pinned in constraints.txt.  casadi's wheel (93 MB) is over the
# device's 64 MiB carry limit, so it is cut down to what IPOPT with MUMPS needs (the libraries
# that _casadi.so and the ipopt/mumps plugins link, found with ldd) and packed as
# casadi-min.tar.xz, with the unversioned .so names as symbolic links.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
grep -qx "/.whl/" .git/info/exclude 2>/dev/null || echo "/.whl/" >>.git/info/exclude
rm -rf .whl && mkdir -p .whl
pin() { grep -i -E "^$1==" constraints.txt; }
plat="--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64
      --platform manylinux2014_x86_64 --platform manylinux1_x86_64"
for name in equinox optax jaxtyping wadler_lindig diffrax lineax optimistix mujoco mujoco-mjx \
  trimesh glfw PyOpenGL websockets etils absl-py casadi; do
  # shellcheck disable=SC2086
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp $plat -d .whl "$(pin "$name")"
done
work=$(mktemp -d)
unzip -q .whl/casadi-*.whl -d "$work/full"
mkdir -p "$work/min/casadi"
cd "$work/full/casadi"
roots="_casadi.so libcasadi_nlpsol_ipopt.so.3.7 libcasadi_linsol_mumps.so.3.7
       libcasadi_linsol_qr.so.3.7 libcasadi_linsol_ldl.so.3.7 libcasadi_conic_qrqp.so.3.7
       libcasadi_importer_shell.so.3.7"
keep=$( (for f in $roots; do echo "$f"; ldd "$f" | awk -v d="$PWD" 'index($3, d) {print $1}'; done) | sort -u)
cp -- *.py $keep "$work/min/casadi/"
cd "$work/min/casadi"
for f in $keep; do
  base=${f%%.so*}.so
  [ "$base" != "$f" ] && [ ! -e "$base" ] && ln -s "$f" "$base"
done
tar cJf "$root/.whl/casadi-min.tar.xz" -C "$work/min" casadi
cd "$root"
rm -f .whl/casadi-*.whl
rm -rf "$work"
du -sh .whl

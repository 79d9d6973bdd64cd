#!/usr/bin/env bash
# One-time set-up of everything d2q needs, owned by the project: a pinned Python venv in .venv/ (from
# PyPI: libtorch for tch, libmujoco for mujoco-rs, Gymnasium) and the link folder mujoco-rs wants.
# Idempotent: a second run only compares a stamp and returns.
#
#   D2Q_TORCH=cpu   (default) lean CPU-only libtorch, 1.3 GB
#   D2Q_TORCH=cuda  full torch wheel with the CUDA stack, 4.7 GB
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
torch_flavour="${D2Q_TORCH:-cpu}"
log="$root/.venv-setup.log"

fail() { echo "d2q setup: error: $*" >&2; exit 1; }

case "$torch_flavour" in
  cpu) torch_requirements="$root/setup/requirements-torch-cpu.txt"; torch_flags=(--no-deps) ;;
  cuda) torch_requirements="$root/setup/requirements-torch-cuda.txt"; torch_flags=() ;;
  *) fail "D2Q_TORCH must be 'cpu' or 'cuda', got '$torch_flavour'" ;;
esac

command -v cargo >/dev/null || fail "cargo not found: install the Rust toolchain (rustup) and retry"

# Python 3.11: the venv's interpreter is what pyo3 links against.
python=""
for candidate in "${D2Q_PYTHON:-}" python3.11 python3; do
  [ -n "$candidate" ] || continue
  if command -v "$candidate" >/dev/null && "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
    python="$(command -v "$candidate")"; break
  fi
done
[ -n "$python" ] || fail "Python 3.11 not found: install it, or point D2Q_PYTHON at a python3.11 binary"

stamp_file="$venv/.d2q-setup-stamp"
stamp="$(cat "$root/setup/setup.sh" "$torch_requirements" "$root/setup/requirements.txt" | sha256sum | cut -d' ' -f1) $torch_flavour"
if [ -f "$stamp_file" ] && [ "$(cat "$stamp_file")" = "$stamp" ]; then
  exit 0
fi

echo "d2q setup: creating the Python venv in .venv (torch: $torch_flavour; log: .venv-setup.log)" >&2
[ -x "$venv/bin/python" ] || "$python" -m venv "$venv" >"$log" 2>&1 || fail "could not create the venv with $python (see $log)"
pip=("$venv/bin/python" -m pip install --disable-pip-version-check --no-input --progress-bar off)
"${pip[@]}" "${torch_flags[@]}" -r "$torch_requirements" >>"$log" 2>&1 \
  || fail "pip could not install libtorch from PyPI: is the registry reachable? (details in $log)"
"${pip[@]}" -r "$root/setup/requirements.txt" >>"$log" 2>&1 \
  || fail "pip could not install mujoco, gymnasium and ray from PyPI: is the registry reachable? (details in $log)"

site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
[ -f "$site/torch/lib/libtorch_cpu.so" ] || fail "libtorch_cpu.so missing under $site/torch/lib after install"

# mujoco-rs links against a folder holding exactly `libmujoco.so`; the wheel ships only the versioned file.
mujoco_so="$site/mujoco/libmujoco.so.3.17.0"
[ -f "$mujoco_so" ] || fail "libmujoco.so.3.17.0 missing under $site/mujoco after install"
mkdir -p "$venv/d2q-lib/mujoco"
ln -sf "$mujoco_so" "$venv/d2q-lib/mujoco/libmujoco.so"
ln -sf "$mujoco_so" "$venv/d2q-lib/mujoco/libmujoco.so.3.17.0"

echo "$stamp" >"$stamp_file"
echo "d2q setup: done" >&2

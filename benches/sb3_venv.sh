#!/usr/bin/env bash
# Makes the bench-only venv benches/.venv-sb3 once (full torch wheel, stable-baselines3 2.9.2,
# gymnasium[mujoco] 1.4.0, mujoco 3.17.0 from PyPI, ~5 GB) and prints its python. SB3 needs an
# importable torch, which the project's lean libtorch install is not. Not part of the test suite.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
sb3_venv="$root/benches/.venv-sb3"
if [ ! -f "$sb3_venv/.ready" ]; then
  echo "creating the bench-only venv $sb3_venv (torch, stable-baselines3)" >&2
  python3 -m venv "$sb3_venv"
  "$sb3_venv/bin/pip" install --disable-pip-version-check -q torch==2.13.0 stable-baselines3==2.9.2 "gymnasium[mujoco]==1.4.0" mujoco==3.17.0 >&2 \
    || { echo "error: pip could not install the SB3 bench venv from PyPI" >&2; exit 1; }
  touch "$sb3_venv/.ready"
fi
echo "$sb3_venv/bin/python"

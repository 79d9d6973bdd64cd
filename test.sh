#!/usr/bin/env bash
# Sets everything up on first use (setup/setup.sh) and runs the whole test suite. The tests run in
# release mode: the learning tests train real networks. Extra arguments go to `cargo test`:
# `./test.sh -p d2q-cli --test experiments -- report_` runs one package's tests by name.
# Every test binary runs even after one fails (--no-fail-fast), so one run shows every failure;
# without arguments, tests/new_plugin.sh follows docs/plugins.md's steps for an outside crate.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
"$root/setup/setup.sh"
cd "$root"

# Whether cargo's own options (those before `--`) include $1.
given() {
  local flag=$1
  shift
  for arg in "$@"; do
    [[ $arg == -- ]] && return 1
    [[ $arg == "$flag" || $arg == "$flag="* || ($flag == -p && $arg == -p?*) ]] && return 0
  done
  return 1
}
options=(--release)
given -p "$@" || given --package "$@" || options+=(--workspace)
given --no-fail-fast "$@" || options+=(--no-fail-fast)
status=0
cargo test "${options[@]}" "$@" || status=$?
# The whole suite (no arguments) also builds a plugin crate outside the repository, as the docs say.
if [[ $# -eq 0 ]]; then
  tests/new_plugin.sh || status=1
fi
exit $status

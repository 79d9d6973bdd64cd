#!/usr/bin/env bash
# Sets everything up on first use (setup/setup.sh) and runs the whole test suite. The tests run in
# release mode: the learning tests train real networks. Extra arguments go to `cargo test`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
"$root/setup/setup.sh"
cd "$root"
cargo test --release --workspace "$@"

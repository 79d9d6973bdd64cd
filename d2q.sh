#!/usr/bin/env bash
# Sets everything up on first use (setup/setup.sh: pinned venv with libtorch, libmujoco and
# Gymnasium), builds the release binary, and runs `d2q` with the given arguments.
#   ./d2q.sh train --algo td3 --env Pendulum-v1 --steps 20000 --seed 0
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
"$root/setup/setup.sh"
# Not --quiet: the first build takes minutes, and cargo's lines show that it is working.
cargo build --release --manifest-path "$root/Cargo.toml" -p d2q-cli
exec "$root/target/release/d2q" "$@"

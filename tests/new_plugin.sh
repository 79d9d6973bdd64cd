#!/usr/bin/env bash
# The steps of docs/plugins.md ("A plugin crate of your own"), run as a user runs them: `d2q
# new-plugin` writes a crate outside the repository; `cargo build --release` in that folder, with
# none of the checkout's cargo settings in the environment, builds it; its binary lists the new
# critic, trains with it (with an option), evaluates the run and refuses a bad option in one line.
# ./test.sh runs it after the cargo tests: a test inside `cargo test` cannot build into the shared
# target folder, whose lock cargo holds while tests run.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
fail() {
  echo "tests/new_plugin.sh: FAILED: $*" >&2
  exit 1
}

cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p d2q-cli
"$root/target/release/d2q" new-plugin "$work/my-critic" > "$work/new-plugin.log" || fail "d2q new-plugin: $(cat "$work/new-plugin.log")"
# A shell outside the checkout has no LIBTORCH etc.; cargo test's environment has them, so drop them.
(cd "$work/my-critic" && env -u LIBTORCH -u MUJOCO_DYNAMIC_LINK_DIR -u PYO3_PYTHON -u CARGO_TARGET_DIR cargo build --release --quiet) ||
  fail "the crate from d2q new-plugin does not build"
bin="$root/target/release/my-critic"
"$bin" list | grep -q "^  my-critic " || fail "my-critic list does not show the critic"
"$bin" list | grep -q "^  mlp " || fail "my-critic list does not show d2q's own critics"

cd "$work"
"$bin" train --algo d2q --env Pendulum-v1 --steps 400 --set start_steps=100 --set eval_every=200 --set eval_episodes=1 --set log_every=100 \
  --set 'agent.hidden=[32, 32]' --set 'agent.critic={type="my-critic",dropout=0.1}' --run-dir run --quiet > train.log 2>&1 ||
  fail "training with the plugin critic: $(cat train.log)"
grep -q '^type = "my-critic"$' run/config.toml && grep -q '^dropout = 0.1$' run/config.toml || fail "run/config.toml does not record the critic and its option"
grep -q '"decorrelation_loss"' run/metrics.jsonl || fail "D2Q did not update with the plugin critic"
"$bin" eval run --episodes 1 --quiet > eval.log 2>&1 || fail "eval of the run: $(cat eval.log)"
grep -q "^d2q on Pendulum-v1: return " eval.log || fail "eval printed no return: $(cat eval.log)"

if "$bin" train --set 'agent.critic={type="my-critic",dropout=2}' --run-dir bad > bad.log 2>&1; then fail "dropout = 2 was accepted"; fi
[[ $(wc -l < bad.log) -eq 1 ]] && grep -q 'option `dropout` must be at least 0 and below 1, got 2' bad.log || fail "a bad option: $(cat bad.log)"
[[ ! -e bad ]] || fail "a refused run left a folder"
echo "tests/new_plugin.sh: a plugin crate written by d2q new-plugin builds outside the repository, lists, trains, evaluates and refuses a bad option"

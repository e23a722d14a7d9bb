#!/usr/bin/env bash
# The README's main command: builds geopredict-eval (into the same target dir as
# scripts/test.sh, so the two share one build) and evaluates. With no arguments it runs the
# default job: the shipped default policy (tasks/default_policy.toml: the multitask
# GeoPredict-small and its sampler setting) on all ten LIBERO-object tasks, at init states
# 40 and 41, which its training data did not use. Any arguments go to geopredict-eval instead.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/geopredict-eval/target}"
# This checkout, for the binary (clones sharing the target dir share its compiled-in paths).
export GEOPREDICT_ROOT="$PWD"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"

default_args=(--suite libero-object --first-trial 40 --trials 2)

if [ $# -eq 0 ]; then
    set -- "${default_args[@]}"
fi
cargo build --release --quiet -p geopredict-harness
exec "$CARGO_TARGET_DIR/release/geopredict-eval" "$@"

#!/usr/bin/env bash
# The README's main command: builds geopredict-eval (into the same target dir as
# scripts/test.sh, so the two share one build) and evaluates. With no arguments it runs the
# default job: the shipped GeoPredict-small checkpoint on LIBERO-object task 0, on init states
# its training data did not use. Any arguments go to geopredict-eval instead.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/geopredict-eval/target}"
# This checkout, for the binary (clones sharing the target dir share its compiled-in paths).
export GEOPREDICT_ROOT="$PWD"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"

default_args=(--suite libero-object --tasks 0 --first-trial 40 --trials 2 --policy geopredict --checkpoint checkpoints/geopredict-small-libero-object-3seeds --noise-scale 0)

if [ $# -eq 0 ]; then
    set -- "${default_args[@]}"
fi
cargo build --release --quiet -p geopredict-harness
exec "$CARGO_TARGET_DIR/release/geopredict-eval" "$@"

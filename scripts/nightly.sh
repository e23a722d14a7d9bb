#!/usr/bin/env bash
# The nightly recipe: preflight the stack, evaluate the suites, report against the previous
# night (paired McNemar per task and suite, non-zero exit on a significant regression) and
# append to the history (CSV + PNG). docs/nightly.md has the cron and CI examples.
#
#   scripts/nightly.sh [POLICY ARGS...]     default: the shipped default (tasks/default_policy.toml)
#
# Settings (environment):
#   NIGHTLY_DIR     where nights go: NIGHTLY_DIR/<UTC date>/, history.csv, history.png
#                   (default results/nightly)
#   NIGHTLY_SUITE   suite or group (default libero: all four LIBERO suites)
#   NIGHTLY_SHARDS  run as this many shards on Ray (envs/python/tools/ray_eval.py; RAY_ADDRESS
#                   picks the cluster, none starts a local instance); default 1: this machine
#   NIGHTLY_ARGS    more geopredict-eval arguments (e.g. "--trials 10" for a quick night)
#   NIGHTLY_PREFLIGHT_ARGS  more preflight arguments (e.g. "--trials 5": the first 5 init
#                   states of each task instead of all 50)
# Rerunning on the same date resumes that night's run.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/geopredict-eval/target}"
# This checkout, for the binary (clones sharing the target dir share its compiled-in paths).
export GEOPREDICT_ROOT="$PWD"
export CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-2}"
dir="${NIGHTLY_DIR:-results/nightly}"
suite="${NIGHTLY_SUITE:-libero}"
shards="${NIGHTLY_SHARDS:-1}"
read -r -a extra <<< "${NIGHTLY_ARGS:-}"
read -r -a preflight_extra <<< "${NIGHTLY_PREFLIGHT_ARGS:-}"
# No policy arguments: no --policy, so the run evaluates the shipped default
# (tasks/default_policy.toml) and its table header says what that policy was trained on.

cargo build --release --quiet -p geopredict-harness
bin="$CARGO_TARGET_DIR/release/geopredict-eval"
mkdir -p "$dir"
night="$dir/$(date -u +%Y-%m-%d)"
# The most recent earlier night with a table is the baseline.
previous=""
for d in $(ls -d "$dir"/20??-??-?? 2>/dev/null | sort); do
    if [ "$d" != "$night" ] && [ -f "$d/summary.json" ]; then previous="$d"; fi
done

"$bin" preflight --suite "$suite" "${preflight_extra[@]}"
if [ "$shards" -gt 1 ]; then
    "$bin" setup --ray
    if [ -e "$night" ]; then
        echo "nightly: $night exists; remove it to rerun a sharded night (each shard resumes on its node)" >&2
        exit 1
    fi
    "${GEOPREDICT_VENV_DIR:-.venv}/ray/bin/python" envs/python/tools/ray_eval.py --shards "$shards" --binary "$bin" --out "$night" -- --suite "$suite" "${extra[@]}" "$@"
else
    "$bin" --suite "$suite" "${extra[@]}" "$@" --out "$night"
fi
"$bin" report "$night" ${previous:+--baseline "$previous"} --history "$dir/history.csv" --fail-on-regression

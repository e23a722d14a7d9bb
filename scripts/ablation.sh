#!/usr/bin/env bash
# Paper Table 3 at small scale: trains each column's config (tasks/train/ablation/*.toml, the
# same data, seed and budget as tasks/train/small.toml, which is the full model's column) on a recorded dataset, evaluates each on
# the held-out init states, and writes results/ablation/table.md (success with Wilson 95 %
# intervals beside the paper's RoboCasa numbers). Every step resumes when rerun.
#
#   scripts/ablation.sh [--tasks T] [--first-trial N] [--trials N] DATA...
#   scripts/ablation.sh results/datasets/libero-object-t0-256 results/datasets/libero-object-t0-256-seed8 \
#       results/datasets/libero-object-t0-256-seed9     # the shipped default's data (three seeds)
#
# Cost here (2-core CPU): ~85 min of training per column at the small config's 2000 steps on
# the three-seed data, ~10 min of evaluation per column for 10 episodes; `pi0` first, `full`
# last. Each column's training resumes from its last save when rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
tasks=0
first=40
trials=10
data=()
while [ $# -gt 0 ]; do
    case "$1" in
        --tasks) tasks=$2; shift 2 ;;
        --first-trial) first=$2; shift 2 ;;
        --trials) trials=$2; shift 2 ;;
        -*) echo "scripts/ablation.sh: unknown option $1 (--tasks, --first-trial, --trials)" >&2; exit 2 ;;
        *) data+=("$1"); shift ;;
    esac
done
[ ${#data[@]} -gt 0 ] || { echo "usage: scripts/ablation.sh [--tasks T] [--first-trial N] [--trials N] DATA..." >&2; exit 2; }
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/geopredict-eval/target}"
# This checkout, for the binary (clones sharing the target dir share its compiled-in paths).
export GEOPREDICT_ROOT="$PWD"
cargo build --release --quiet -p geopredict-harness -j "${CARGO_BUILD_JOBS:-2}"
bin="$CARGO_TARGET_DIR/release/geopredict-eval"
out=results/ablation
mkdir -p "$out"
for column in pi0 history future depth_only tracks_depth full; do
    # The full model (G^total) is the small config itself, the default checkpoint's recipe: a copy
    # of that run's folder into $out/full/checkpoint is taken as finished, not trained again.
    config="tasks/train/ablation/$column.toml"
    [ "$column" = full ] && config=tasks/train/small.toml
    "$bin" train --config "$config" --data "${data[@]}" --out "$out/$column/checkpoint"
    policy=geopredict
    [ "$column" = pi0 ] && policy=pi0
    "$bin" --suite libero-object --tasks "$tasks" --first-trial "$first" --trials "$trials" --rerun off \
        --policy "$policy" --checkpoint "$out/$column/checkpoint" --out "$out/$column/eval"
done
"$bin" setup --stack reference >/dev/null
.venv/reference/bin/python envs/python/tools/ablation_table.py "$out" > "$out/table.md"
cat "$out/table.md"

#!/usr/bin/env bash
# Paper Table 3 at small scale: trains each column's config (tasks/train/ablation/*.toml, the
# same data, seed and budget as tasks/train/small.toml, which is the full model's column) on the
# default checkpoint's three datasets, evaluates each on the held-out init states, and writes
# results/ablation/table.md (success with Wilson 95 % intervals beside the paper's RoboCasa
# numbers). Every step resumes when rerun.
#
#   scripts/ablation.sh [--columns pi0,history,...] [--tasks T] [--first-trial N] [--trials N] [DATA...]
#
# Without DATA it uses results/datasets/libero-object-t0-256{,-seed8,-seed9}, the default
# checkpoint's data, and records any of them that is missing (the seeded `record` commands
# docs/training.md gives; ~20 min each here, 4.4 GB each).
#
# Cost here (2-core CPU): ~85 min of training per GeoPredict column and ~60 for pi0 at the small
# config's 2000 steps on the three-seed data, ~10 min of evaluation per column for 10 episodes.
# The whole table does not fit one session, so `--columns` picks some, and what a column leaves
# that is worth keeping is small and tracked by git (.gitignore): results/ablation/<column>/
# eval/{summary.json,summary.csv,episodes.jsonl,run.json} and checkpoint/{train.json,losses.csv}; the weights
# and the datasets are remade by this command; a measured column is skipped. The full model's
# column is the default checkpoint's own run (a symlink to checkpoints/), not trained again.
set -euo pipefail
cd "$(dirname "$0")/.."
all_columns=pi0,history,future,depth_only,tracks_depth,full
columns=$all_columns
tasks=0
first=40
trials=10
data=()
while [ $# -gt 0 ]; do
    case "$1" in
        --columns) columns=$2; shift 2 ;;
        --tasks) tasks=$2; shift 2 ;;
        --first-trial) first=$2; shift 2 ;;
        --trials) trials=$2; shift 2 ;;
        -*) echo "scripts/ablation.sh: unknown option $1 (--columns, --tasks, --first-trial, --trials)" >&2; exit 2 ;;
        *) data+=("$1"); shift ;;
    esac
done
for column in ${columns//,/ }; do
    case ",$all_columns," in
        *",$column,"*) ;;
        *) echo "scripts/ablation.sh: unknown column $column (one of $all_columns)" >&2; exit 2 ;;
    esac
done
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/geopredict-eval/target}"
# This checkout, for the binary (clones sharing the target dir share its compiled-in paths).
export GEOPREDICT_ROOT="$PWD"
cargo build --release --quiet -p geopredict-harness -j "${CARGO_BUILD_JOBS:-2}"
bin="$CARGO_TARGET_DIR/release/geopredict-eval"
shipped=checkpoints/geopredict-small-libero-object-3seeds
out=results/ablation
# A column is measured when its evaluation has all its episodes (tracked by git, so a new
# machine does not train it again).
measured() {
    local episodes="$out/$1/eval/episodes.jsonl"
    [ -f "$episodes" ] && [ "$(wc -l < "$episodes")" -ge "$trials" ]
}
needs_data=0
for column in ${columns//,/ }; do
    [ "$column" = full ] || measured "$column" || needs_data=1
done
if [ ${#data[@]} -eq 0 ] && [ $needs_data = 1 ]; then
    # The default's recipe (docs/training.md): the protocol's own seed, then --seed 8 and 9.
    for seed in protocol 8 9; do
        dir=results/datasets/libero-object-t0-256
        seed_arg=()
        [ $seed = protocol ] || { dir=$dir-seed$seed; seed_arg=(--seed $seed); }
        data+=("$dir")
        "$bin" record --suite libero-object --tasks 0 --trials 40 --expert-randomize --expert-noise 0.05 \
            --image-size 256 "${seed_arg[@]}" --rerun off --out "$dir"
    done
fi
mkdir -p "$out"
for column in ${columns//,/ }; do
    ckpt="$out/$column/checkpoint"
    if measured "$column"; then
        echo "ablation: $column is measured ($out/$column/eval); remove $out/$column to measure it again"
        continue
    fi
    if [ "$column" = full ]; then
        # The full model (G^total) is small.toml, the default checkpoint's recipe and run: its
        # column links to it (a tracked symlink) instead of training or copying it.
        [ -e "$ckpt" ] || { mkdir -p "$out/full"; ln -s "../../../$shipped" "$ckpt"; }
    else
        "$bin" train --config "tasks/train/ablation/$column.toml" --data "${data[@]}" --out "$ckpt"
    fi
    policy=geopredict
    [ "$column" = pi0 ] && policy=pi0
    "$bin" --suite libero-object --tasks "$tasks" --first-trial "$first" --trials "$trials" --rerun off \
        --policy "$policy" --checkpoint "$ckpt" --out "$out/$column/eval"
done
"$bin" setup --stack reference >/dev/null
.venv/reference/bin/python envs/python/tools/ablation_table.py "$out" > "$out/table.md"
cat "$out/table.md"

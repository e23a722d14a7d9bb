#!/usr/bin/env bash
# Paper Table 3 at small scale: trains each column's config (tasks/train/ablation/*.toml, the
# same data, seed and budget as tasks/train/small.toml, which is the full model's column) on the
# default checkpoint's three datasets, evaluates each on the held-out init states with several
# noise seeds, and writes results/ablation/table.md (success with Wilson 95 % intervals, each
# column paired episode by episode with the full model, beside the paper's RoboCasa numbers).
# Every step resumes when rerun.
#
#   scripts/ablation.sh [--columns pi0,history,...] [--seeds 7,8,...] [--tasks T] [--first-trial N] [--trials N] [DATA...]
#
# Without DATA it uses results/datasets/libero-object-t0-256{,-seed8,-seed9}, the default
# checkpoint's data, and records any of them that is missing (the seeded `record` commands
# docs/training.md gives; ~15 min each here, 4.4 GB each).
#
# Seeds: each column runs the same held-out episodes once per seed (policy noise and env seed),
# 7 to 11 by default: ten episodes at one seed move by several successes from seed to seed, fifty
# tell the columns apart. The protocol's own seed (openpi: 7) writes <column>/eval/, any other
# <column>/eval-seed<S>/ (`--seed S`).
#
# Cost here (2-core CPU): ~35-45 min of training for a depth column (G^init or G^total), ~25 for pi0 and
# the track-only columns, at the small config's 2000 steps on the three-seed data; ~4-5 min of
# evaluation per seed. The whole table does not fit one session, so `--columns` picks some, and
# what a column leaves that is worth keeping is small and tracked by git (.gitignore):
# results/ablation/<column>/eval*/{summary.json,summary.csv,episodes.jsonl,run.json} and
# checkpoint/{train.json,losses.csv}; the weights and the datasets are remade by this command; a
# measured seed of a column is skipped, and a column with all its seeds measured is not trained.
# The full model's column is the default checkpoint's own run (a symlink to checkpoints/), not
# trained again.
set -euo pipefail
cd "$(dirname "$0")/.."
all_columns=pi0,history,future,depth_only,tracks_depth,full
columns=$all_columns
seeds=7,8,9,10,11
tasks=0
first=40
trials=10
data=()
while [ $# -gt 0 ]; do
    case "$1" in
        --columns) columns=$2; shift 2 ;;
        --seeds) seeds=$2; shift 2 ;;
        --tasks) tasks=$2; shift 2 ;;
        --first-trial) first=$2; shift 2 ;;
        --trials) trials=$2; shift 2 ;;
        -*) echo "scripts/ablation.sh: unknown option $1 (--columns, --seeds, --tasks, --first-trial, --trials)" >&2; exit 2 ;;
        *) data+=("$1"); shift ;;
    esac
done
for column in ${columns//,/ }; do
    case ",$all_columns," in
        *",$column,"*) ;;
        *) echo "scripts/ablation.sh: unknown column $column (one of $all_columns)" >&2; exit 2 ;;
    esac
done
for seed in ${seeds//,/ }; do
    case "$seed" in
        ''|*[!0-9]*) echo "scripts/ablation.sh: --seeds takes comma-separated integers (got $seeds)" >&2; exit 2 ;;
    esac
done
# The protocol's seed, the one a run without --seed uses (tasks/protocols/openpi.toml).
protocol_seed=$(sed -n 's/^seed = \([0-9]*\).*/\1/p' tasks/protocols/openpi.toml)
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/geopredict-eval/target}"
# This checkout, for the binary (clones sharing the target dir share its compiled-in paths).
export GEOPREDICT_ROOT="$PWD"
cargo build --release --quiet -p geopredict-harness -j "${CARGO_BUILD_JOBS:-2}"
bin="$CARGO_TARGET_DIR/release/geopredict-eval"
shipped=checkpoints/geopredict-small-libero-object-3seeds
out=results/ablation
# A column's seed is measured when its evaluation has all its episodes (tracked by git, so a new
# machine does not run it again); a column is measured when all its seeds are.
eval_dir() {
    if [ "$2" = "$protocol_seed" ]; then echo "$out/$1/eval"; else echo "$out/$1/eval-seed$2"; fi
}
seed_measured() {
    local episodes
    episodes="$(eval_dir "$1" "$2")/episodes.jsonl"
    [ -f "$episodes" ] && [ "$(wc -l < "$episodes")" -ge "$trials" ]
}
measured() {
    local seed
    for seed in ${seeds//,/ }; do
        seed_measured "$1" "$seed" || return 1
    done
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
        echo "ablation: $column is measured at seeds $seeds ($out/$column/eval*); remove a seed's folder to measure it again"
        continue
    fi
    if [ "$column" = full ]; then
        # The full model (G^total) is small.toml, the default checkpoint's recipe and run: its
        # column links to it (a tracked symlink) instead of training or copying it.
        [ -e "$ckpt" ] || { mkdir -p "$out/full"; ln -s "../../../$shipped" "$ckpt"; }
    else
        # A clone keeps only a column's train.json and losses.csv: a seed not yet measured there
        # needs the weights, so the column is trained again (same config, data and seed).
        if [ -f "$ckpt/train.json" ] && [ ! -f "$ckpt/model.safetensors" ]; then
            echo "ablation: $column's weights are not here (git keeps only its train.json and losses.csv); training it again"
            rm -f "$ckpt/train.json" "$ckpt/losses.csv"
        fi
        "$bin" train --config "tasks/train/ablation/$column.toml" --data "${data[@]}" --out "$ckpt"
    fi
    policy=geopredict
    [ "$column" = pi0 ] && policy=pi0
    for seed in ${seeds//,/ }; do
        seed_measured "$column" "$seed" && continue
        seed_arg=()
        [ "$seed" = "$protocol_seed" ] || seed_arg=(--seed "$seed")
        "$bin" --suite libero-object --tasks "$tasks" --first-trial "$first" --trials "$trials" "${seed_arg[@]}" \
            --rerun off --policy "$policy" --checkpoint "$ckpt" --out "$(eval_dir "$column" "$seed")"
    done
done
"$bin" setup --stack reference >/dev/null
.venv/reference/bin/python envs/python/tools/ablation_table.py "$out" > "$out/table.md.tmp"
mv "$out/table.md.tmp" "$out/table.md"
cat "$out/table.md"

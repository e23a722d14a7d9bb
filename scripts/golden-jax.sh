#!/usr/bin/env bash
# Makes a golden pi0 set with openpi's own JAX pi0 on CPU (envs/python/tools/golden_jax.py says
# what it computes and how). Not part of the tests: the sets it made are committed.
#
#   scripts/golden-jax.sh OUT_DIR VARIANT [golden_jax.py options]
#
# First use makes .venv/jax-golden (openpi's pins at 15a9616: jax/jaxlib 0.5.3, flax 0.10.2,
# numpy 1.26.4) and clones openpi at 15a9616 into it; OPENPI_SRC=DIR uses a checkout of that
# commit instead (no GitHub access needed). The sets under tests/golden were made by:
#
#   scripts/golden-jax.sh tests/golden/pi0_mu14 mu/14 --inputs ../shared/golden/pi0_tiny/pi0_tiny_io.safetensors
#   scripts/golden-jax.sh tests/golden/pi0_mixed mu/14 --image-size 112 --lm 96,2,192,4,2,32 \
#       --expert 48,2,96,4,2,32 --action-dim 8 --horizon 10 --max-token-len 24 --prompt-lens 24,1 \
#       --masked 1:base_0_rgb,0:left_wrist_0_rgb --times 0.05,0.999
#
# and `scripts/golden-jax.sh DIR Ti/14 --inputs ../shared/golden/pi0_tiny/pi0_tiny_io.safetensors`
# remakes the shared set's weights bit for bit.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { echo "usage: scripts/golden-jax.sh OUT_DIR VARIANT [options] (see envs/python/tools/golden_jax.py --help)" >&2; exit 2; }
venv=.venv/jax-golden
commit=15a9616a00943ada6c20a0f158e3adb39df2ccac
if [ ! -x "$venv/bin/python" ]; then
    python=$(command -v python3.11 || command -v python3)
    "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "scripts/golden-jax.sh: openpi needs Python >= 3.11; $python is older" >&2; exit 1; }
    "$python" -m venv "$venv.partial"
    "$venv.partial/bin/pip" install -q jax==0.5.3 jaxlib==0.5.3 flax==0.10.2 numpy==1.26.4 ml-dtypes==0.4.1 \
        tensorstore==0.1.74 orbax-checkpoint==0.11.13 jaxtyping==0.2.36 beartype==0.19.0 chex==0.1.90 \
        ml_collections==1.0.0 einops augmax safetensors typing-extensions
    mv "$venv.partial" "$venv"
fi
src=${OPENPI_SRC:-$venv/openpi}
if [ ! -f "$src/src/openpi/models/pi0.py" ]; then
    [ -z "${OPENPI_SRC:-}" ] || { echo "scripts/golden-jax.sh: $OPENPI_SRC is not an openpi checkout (no src/openpi/models/pi0.py)" >&2; exit 1; }
    rm -rf "$src.partial" && git init -q "$src.partial"
    git -C "$src.partial" fetch -q --depth 1 https://github.com/Physical-Intelligence/openpi "$commit"
    git -C "$src.partial" checkout -q FETCH_HEAD
    mv "$src.partial" "$src"
fi
JAX_PLATFORMS=cpu PYTHONPATH="$src/src" exec "$venv/bin/python" envs/python/tools/golden_jax.py "$@"

# Makes policy/tests/fixtures/jax_resize.bin: openpi's model-side resize-with-pad (jax.image.resize,
# method "linear", JAX's default antialias=True, rounded to u8) on formula images the Rust test
# rebuilds. Needs jax (not in the pinned venvs): python -m venv /tmp/j && /tmp/j/bin/pip install "jax[cpu]"
# && /tmp/j/bin/python envs/python/tools/make_jax_resize_fixture.py policy/tests/fixtures/jax_resize.bin
import numpy as np, jax, jax.numpy as jnp, sys
def image(h, w):
    i, j, c = np.meshgrid(np.arange(h), np.arange(w), np.arange(3), indexing="ij")
    return ((i * 37 + j * 11 + c * 101) ** 2 % 256).astype(np.uint8)
def openpi_resize(img, size):
    h, w = img.shape[:2]
    ratio = max(w / size, h / size)
    rh, rw = int(h / ratio), int(w / ratio)
    r = jax.image.resize(jnp.asarray(img), (rh, rw, 3), method="linear")
    r = np.asarray(jnp.round(r).clip(0, 255).astype(jnp.uint8))
    out = np.zeros((size, size, 3), np.uint8)
    t, l = (size - rh) // 2, (size - rw) // 2
    out[t:t + rh, l:l + rw] = r
    return out
out = b"".join(openpi_resize(image(h, w), s).tobytes() for h, w, s in [(224, 224, 48), (37, 53, 16), (10, 12, 31)])
open(sys.argv[1], "wb").write(out)
print(len(out), jax.__version__)

"""openpi's LIBERO client's image preprocessing (examples/libero/main.py), with the
`openpi-client` package's own image tools: the raw OpenGL frame rotated 180 degrees
(`img[::-1, ::-1]`), then `image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))`.
tests/openpi_ws.rs compares what `--policy ws://..` sends with it.

    .venv/openpi-client/bin/python envs/python/tools/openpi_client_images.py UPRIGHT.rgb H W OUT.rgb

UPRIGHT.rgb is a frame as envs/python/tools/openpi_sequence.py writes it (raw u8 HxWx3, top row
first); OUT.rgb gets the 224x224x3 bytes openpi's client would send.
"""

import sys

import numpy as np
from openpi_client import image_tools


def main():
    src, h, w, dst = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    upright = np.fromfile(src, dtype=np.uint8).reshape(h, w, 3)
    raw = upright[::-1]  # as env.step returns it: bottom row first
    img = np.ascontiguousarray(raw[::-1, ::-1])
    out = image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))
    np.ascontiguousarray(out).tofile(dst)


if __name__ == "__main__":
    main()

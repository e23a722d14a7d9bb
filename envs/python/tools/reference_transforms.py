"""Reference implementations, with the libraries the public LIBERO clients use, of the
transforms geopredict-eval reimplements in Rust; the parity tests compare the two bit for bit.

    reference_transforms.py resize IN.rgb H W OUT_H OUT_W OUT.rgb   # raw u8 RGB files
    reference_transforms.py axisangle QUATS.f64 OUT.f64             # [N,4] xyzw -> [N,3]

`resize` is openpi's resize-with-pad rule on a uint8 image: keep the aspect ratio, resize with
Pillow's bilinear filter, centre on zeros. `axisangle` is robosuite's quat2axisangle.
"""

import sys

import numpy as np


def resize_with_pad(img, out_h, out_w):
    from PIL import Image

    h, w = img.shape[:2]
    if (h, w) == (out_h, out_w):
        return img
    ratio = max(w / out_w, h / out_h)
    rh, rw = int(h / ratio), int(w / ratio)
    resized = np.asarray(Image.fromarray(img).resize((rw, rh), resample=Image.BILINEAR))
    out = np.zeros((out_h, out_w, 3), dtype=np.uint8)
    top, left = max(0, int((out_h - rh) / 2)), max(0, int((out_w - rw) / 2))
    out[top:top + rh, left:left + rw] = resized
    return out


def main():
    cmd = sys.argv[1]
    if cmd == "resize":
        src, h, w, oh, ow, dst = sys.argv[2:8]
        img = np.fromfile(src, dtype=np.uint8).reshape(int(h), int(w), 3)
        resize_with_pad(img, int(oh), int(ow)).tofile(dst)
    elif cmd == "axisangle":
        from robosuite.utils.transform_utils import quat2axisangle

        quats = np.fromfile(sys.argv[2], dtype=np.float64).reshape(-1, 4)
        np.stack([quat2axisangle(q.copy()) for q in quats]).astype(np.float64).tofile(sys.argv[3])
    else:
        sys.exit(f"unknown command {cmd}")


if __name__ == "__main__":
    main()

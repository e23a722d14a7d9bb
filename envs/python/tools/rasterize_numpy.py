"""NumPy reference of geopredict-eval's depth rasterizer forward (policy/src/geopredict/rasterizer.rs), the
3DGS rule with the constants of issue 4: camera-space centre t = W mu + b (skipped when
t_z <= 0.01), Sigma' = J W R S S^T R^T W^T J^T + 0.3 I, centre (fx t_x/t_z + cx, fy t_y/t_z + cy),
pixel (r, c) at (c + 0.5, r + 0.5), alpha = min(0.99, o exp(-q/2)), alpha < 1/255 skipped, front
to back by t_z (ties by index), a pixel stops before the contribution that would bring
T (1 - alpha) below 1e-4; depth = sum T_i alpha_i t_z,i, alpha = sum T_i alpha_i.

    rasterize_numpy.py IN.safetensors [--out OUT.safetensors] [--iters N]

IN holds `render-depth`'s inputs (means, quats, scales, opacities, K, world_to_cam, image_hw;
grad_depth is ignored). Prints the forward time (median of N runs, default 3) and, with --out,
writes `depth` and `alpha` [H, W] (f32). Everything is float32 in the Rust code's order of
operations (sums left to right, transmittance and depth accumulated sequentially) and with the
rule's own exp (exp_f32 in policy/src/geopredict/rasterizer.rs, mirrored here), so the results match the Rust ones
bit for bit except where NumPy's float32 log (in the 1/255 cut) rounds unlike libm's.

Vectorised: the projection over all Gaussians at once; compositing per 16x16 tile over chunks
of the tile's depth-sorted list, alpha for every (pixel, Gaussian) pair of a chunk as one array,
a cumulative product for transmittance, stopping once every pixel of the tile has stopped.
safetensors is parsed by hand (8-byte little-endian header length, JSON header, raw data).
"""

import argparse
import json
import struct
import sys
import time

import numpy as np

F = np.float32
NEAR = F(0.01)
COV_BLUR = F(0.3)
MAX_ALPHA = F(0.99)
MIN_ALPHA = F(1.0) / F(255.0)
MIN_T = F(1e-4)
TILE = 16
# The rule's exp (exp_f32 in policy/src/geopredict/rasterizer.rs): Cody-Waite reduction and a Taylor polynomial,
# float32 mul/add only, so that it rounds exactly as the Rust code does.
EXP_LO, EXP_HI = F(-87.0), F(88.0)
ROUND_MAGIC = F(12582912.0)
LOG2_E = F(1.4426950408889634)
LN2_HI, LN2_LO = F(0.693359375), F(-2.12194440e-4)
EXP_POLY = [F(1.0) / F(d) for d in (5040.0, 720.0, 120.0, 24.0, 6.0, 2.0)]

DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32, "F16": np.float16, "U8": np.uint8}


def exp_f32(x):
    """e^x within 2 ulp, bit for bit the Rust rasterizer's exp_f32 (float32 in, float32 out)."""
    x = np.fmin(np.fmax(x, EXP_LO), EXP_HI)
    n = (x * LOG2_E + ROUND_MAGIC) - ROUND_MAGIC
    r = (x - n * LN2_HI) - n * LN2_LO
    z = r * r
    y = np.full_like(r, EXP_POLY[0])
    for c in EXP_POLY[1:]:
        y = y * r + c
    y = (y * z + r) + F(1.0)
    scale = ((n + F(127.0)) * F(8388608.0)).astype(np.int32).view(np.float32)
    return y * scale


def read_safetensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    base = 8 + n
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        s, e = info["data_offsets"]
        dt = np.dtype(DTYPES[info["dtype"]]).newbyteorder("<")
        out[name] = np.frombuffer(raw[base + s:base + e], dtype=dt).reshape(info["shape"])
    return out


def write_safetensors(path, tensors):
    header, blobs, off = {}, [], 0
    for name, arr in tensors.items():
        arr = np.ascontiguousarray(arr, dtype="<f4")
        b = arr.tobytes()
        header[name] = {"dtype": "F32", "shape": list(arr.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


def project(means, quats, scales, opac, K, W):
    """Per Gaussian: depth, centre, conic (a, b, c), q_cut; and which ones survive."""
    mu = [means[:, k] for k in range(3)]
    t = [W[r, 0] * mu[0] + W[r, 1] * mu[1] + W[r, 2] * mu[2] + W[r, 3] for r in range(3)]
    keep = t[2] > NEAR
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    q = [quats[:, k] for k in range(4)]
    n = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = (v / n for v in q)
    one, two = F(1.0), F(2.0)
    R = [
        [one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y)],
        [two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x)],
        [two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y)],
    ]
    s = [scales[:, k] for k in range(3)]
    M = [[R[a][b] * s[b] for b in range(3)] for a in range(3)]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tz = t[2]
        tz2 = tz * tz
        zero = np.zeros_like(tz)
        J = [[fx / tz, zero, -fx * t[0] / tz2], [zero, fy / tz, -fy * t[1] / tz2]]
        JW = [[J[a][0] * W[0, b] + J[a][1] * W[1, b] + J[a][2] * W[2, b] for b in range(3)] for a in range(2)]
        P = [[JW[a][0] * M[0][b] + JW[a][1] * M[1][b] + JW[a][2] * M[2][b] for b in range(3)] for a in range(2)]

        def dot(u, v):
            return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

        sa = dot(P[0], P[0]) + COV_BLUR
        sb = dot(P[0], P[1])
        sc = dot(P[1], P[1]) + COV_BLUR
        det = sa * sc - sb * sb
        keep &= det > 0
        q_max = F(2.0) * np.log(opac / MIN_ALPHA)
        keep &= q_max > 0
        u = fx * t[0] / tz + cx
        v = fy * t[1] / tz + cy
        conic = (sc / det, -sb / det, sa / det)
        q_cut = q_max + F(1e-3)
    return keep, tz, u, v, conic, q_cut


def pixel_boxes(u, v, conic, q_cut, h, w):
    """Inclusive pixel box outside which q > q_cut for certain (as the Rust cull; float64)."""
    a, b, c = (x.astype(np.float64) for x in conic)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        det = a * c - b * b
        k = (a + c) ** 2 / det
        q_box = (q_cut.astype(np.float64) + 1e-3) * (1.0 + 2e-6 * k)
        hx = np.sqrt(q_box * c / det) + 1e-3
        hy = np.sqrt(q_box * a / det) + 1e-3
        u64, v64 = u.astype(np.float64), v.astype(np.float64)
        ok = (a > 0) & (c > 0) & (det > 0) & (k <= 1e5) & np.isfinite(hx) & np.isfinite(hy) & np.isfinite(u64) & np.isfinite(v64)
        c0 = np.where(ok, np.clip(np.ceil(u64 - hx - 0.5), 0, w), 0)
        c1 = np.where(ok, np.clip(np.floor(u64 + hx - 0.5), -1, w - 1), w - 1)
        r0 = np.where(ok, np.clip(np.ceil(v64 - hy - 0.5), 0, h), 0)
        r1 = np.where(ok, np.clip(np.floor(v64 + hy - 0.5), -1, h - 1), h - 1)
    return c0.astype(np.int64), c1.astype(np.int64), r0.astype(np.int64), r1.astype(np.int64)


def composite_tile(xs, ys, g, idx):
    """Depth and alpha of the pixels (xs, ys) over the sorted splat indices idx."""
    cx, cy, ca, cb2, cc, op, qc, dz = g
    npx = xs.shape[0]
    T = np.ones(npx, F)
    D = np.zeros(npx, F)
    A = np.zeros(npx, F)
    alive = np.arange(npx)
    start, chunk = 0, 64
    while start < idx.shape[0] and alive.shape[0] > 0:
        sel = idx[start:start + chunk]
        start += chunk
        chunk = min(chunk * 2, 1024)
        x, y = xs[alive][:, None], ys[alive][:, None]
        dx = x - cx[sel][None, :]
        dy = y - cy[sel][None, :]
        q = ca[sel] * dx * dx + cb2[sel] * dx * dy + cc[sel] * dy * dy
        al = np.fmin(op[sel] * exp_f32(F(-0.5) * q), MAX_ALPHA)
        al[q > qc[sel]] = 0
        contrib = al >= MIN_ALPHA
        fac = np.where(contrib, F(1.0) - al, F(1.0))
        Tc = np.cumprod(np.concatenate([T[alive][:, None], fac], axis=1), axis=1)
        valid = contrib & (Tc[:, 1:] >= MIN_T)
        ta = np.where(valid, Tc[:, :-1] * al, F(0.0))
        td = ta * dz[sel][None, :]
        D[alive] = np.cumsum(np.concatenate([D[alive][:, None], td], axis=1), axis=1)[:, -1]
        A[alive] = np.cumsum(np.concatenate([A[alive][:, None], ta], axis=1), axis=1)[:, -1]
        stopped = (contrib & ~valid).any(axis=1)
        # Not stopped: T after the chunk is the last cumulative product.
        T[alive] = np.where(stopped, T[alive], Tc[:, -1])
        alive = alive[~stopped]
    return D, A


def render(t):
    means = t["means"].astype(F)
    quats = t["quats"].astype(F)
    scales = t["scales"].astype(F)
    opac = t["opacities"].astype(F)
    K = t["K"].astype(F)
    W = t["world_to_cam"].astype(F)
    h, w = (int(v) for v in t["image_hw"])
    keep, tz, u, v, conic, q_cut = project(means, quats, scales, opac, K, W)
    ids = np.nonzero(keep)[0]
    order = ids[np.lexsort((ids, tz[ids]))]  # by depth, ties by index
    tz, u, v = tz[order], u[order], v[order]
    conic = tuple(x[order] for x in conic)
    q_cut, op = q_cut[order], opac[order]
    c0, c1, r0, r1 = pixel_boxes(u, v, conic, q_cut, h, w)
    nonempty = (c0 <= c1) & (r0 <= r1)
    g = (u, v, conic[0], F(2.0) * conic[1], conic[2], op, q_cut, tz)
    depth = np.zeros((h, w), F)
    alpha = np.zeros((h, w), F)
    for ty in range((h + TILE - 1) // TILE):
        y0, y1 = ty * TILE, min(h, ty * TILE + TILE)
        in_row = np.nonzero(nonempty & (r0 <= y1 - 1) & (r1 >= y0))[0]
        for tx in range((w + TILE - 1) // TILE):
            x0, x1 = tx * TILE, min(w, tx * TILE + TILE)
            idx = in_row[(c0[in_row] <= x1 - 1) & (c1[in_row] >= x0)]
            rr, cc = np.meshgrid(np.arange(y0, y1), np.arange(x0, x1), indexing="ij")
            xs = cc.ravel().astype(F) + F(0.5)
            ys = rr.ravel().astype(F) + F(0.5)
            D, A = composite_tile(xs, ys, g, idx)
            depth[y0:y1, x0:x1] = D.reshape(y1 - y0, x1 - x0)
            alpha[y0:y1, x0:x1] = A.reshape(y1 - y0, x1 - x0)
    return depth, alpha


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("--out")
    ap.add_argument("--iters", type=int, default=3)
    args = ap.parse_args(argv)
    t = read_safetensors(args.input)
    times = []
    for _ in range(max(1, args.iters)):
        t0 = time.perf_counter()
        depth, alpha = render(t)
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    n = t["means"].shape[0]
    print(f"numpy forward {times[len(times) // 2]:.1f} ms (median of {len(times)}), {n} Gaussians, {depth.shape[0]}x{depth.shape[1]}")
    if args.out:
        write_safetensors(args.out, {"depth": depth, "alpha": alpha})


if __name__ == "__main__":
    main(sys.argv[1:])

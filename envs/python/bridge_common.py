"""What both bridges (libero_bridge.py, robocasa_bridge.py) share, so that both simulators'
results are stamped alike and their observations mean the same."""

import numpy as np


def package_versions(names):
    """`names`' installed versions ("missing" when absent) and Python's, stamped on every result
    (a protocol is only comparable inside one stack)."""
    import sys
    from importlib import metadata

    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    out["python"] = sys.version.split()[0]
    return out


def read_camera(sim, obs, name, size, with_depth):
    """One camera as Rust reads it: the raw OpenGL-order frame, metric depth when the camera
    renders it, the intrinsics at the render size and the camera-to-world pose.
    `obs` is robosuite's observation dict; `with_depth` reads `{name}_depth` (a z-buffer in
    [0, 1]) and converts it to metres, refusing a frame the renderer left partly unwritten."""
    from robosuite.utils import camera_utils as cu

    cam = {
        "name": name,
        "rgb": obs[f"{name}_image"],
        "intrinsics": cu.get_camera_intrinsic_matrix(sim, name, size, size),
        "cam_to_world": cu.get_camera_extrinsic_matrix(sim, name),
    }
    if with_depth:
        zbuf = obs[f"{name}_depth"]
        bad = ~((zbuf >= 0.0) & (zbuf <= 1.0))
        if bad.any():
            raise ValueError(f"camera {name}: {int(bad.sum())} depth-buffer values outside [0, 1] "
                             f"(first {zbuf[bad][:4].tolist()}); the renderer returned a broken frame")
        cam["depth"] = np.ascontiguousarray(cu.get_real_depth_map(sim, zbuf), dtype=np.float32)
    return cam

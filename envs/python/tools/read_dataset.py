"""Read a geopredict-eval dataset episode with numpy alone, and optionally check it by replay.

    python read_dataset.py DATA/episodes/<key>.safetensors            # print tensors and metadata
    python read_dataset.py DATA/episodes/<key>.safetensors --replay   # re-execute its actions

A dataset episode is a plain safetensors file (8-byte little-endian header length, a JSON
header, raw little-endian tensors), so this reader needs nothing but numpy; the `safetensors`
package's `safetensors.numpy.load_file` reads it too. The format: docs/dataset.md.

`--replay` rebuilds the episode's LIBERO env the way the harness's worker does (the run
folder's run.json gives the protocol), executes the recorded actions, and checks that every
frame's keypoints, proprioception, camera images and depth equal what the file holds, and
that the env reports success at the end. It prints one JSON line with the comparison.
"""

import json
import os
import struct
import sys

import numpy as np

DTYPES = {"U8": np.uint8, "F32": np.float32, "F64": np.float64, "I64": np.int64, "BOOL": np.bool_}


def load(path):
    """(tensors, metadata): every tensor as a numpy array, and the `__metadata__` strings."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    meta = header.pop("__metadata__", {})
    tensors = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        tensors[name] = np.frombuffer(data[start:end], dtype=DTYPES[info["dtype"]]).reshape(info["shape"])
    return tensors, meta


def replay(path, tensors, episode):
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    import libero_bridge

    run_dir = os.path.dirname(os.path.dirname(os.path.abspath(path)))
    with open(os.path.join(run_dir, "run.json")) as f:
        protocol = json.load(f)["protocol_settings"]
    cams = episode["cameras"]
    size = tensors[f"{cams[0]}.rgb"].shape[1] if cams else protocol["render_size"]
    env = libero_bridge.LiberoTaskEnv(episode["benchmark"], episode["task_index"], size, cams,
                                      protocol["hard_reset"], protocol["fast_render"])
    env.reset(episode["init_state_index"], episode["seed"], protocol["reset_sim_data"])
    for _ in range(protocol["wait_steps"]):
        env.step(np.asarray(protocol["wait_action"], dtype=np.float64))
    worst = {"keypoints": 0.0, "eef_pos": 0.0, "joint_pos": 0.0, "rgb": 0, "depth": 0.0}
    done = False
    actions = tensors["action"].astype(np.float64)
    for t in range(len(actions)):
        o = env.observe()
        worst["keypoints"] = max(worst["keypoints"], float(np.abs(o["keypoints"] - tensors["keypoints"][t]).max()))
        worst["eef_pos"] = max(worst["eef_pos"], float(np.abs(o["eef_pos"] - tensors["eef_pos"][t]).max()))
        worst["joint_pos"] = max(worst["joint_pos"], float(np.abs(o["joint_pos"] - tensors["joint_pos"][t]).max()))
        for cam in o["cameras"]:
            upright_rgb = cam["rgb"][::-1]
            upright_depth = cam["depth"][::-1, :, 0]
            worst["rgb"] = max(worst["rgb"], int(np.abs(upright_rgb.astype(int) - tensors[f"{cam['name']}.rgb"][t]).max()))
            worst["depth"] = max(worst["depth"], float(np.abs(upright_depth - tensors[f"{cam['name']}.depth"][t]).max()))
        done = env.step(actions[t])
    return {"steps": len(actions), "success": bool(done), "max_abs_diff": worst}


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    path = sys.argv[1]
    tensors, meta = load(path)
    episode = json.loads(meta["episode"])
    if "--replay" in sys.argv[2:]:
        print(json.dumps(replay(path, tensors, episode)))
        return
    print(json.dumps(episode, indent=2))
    for name, arr in sorted(tensors.items()):
        print(f"{name:32s} {str(arr.dtype):8s} {list(arr.shape)}")


if __name__ == "__main__":
    main()

"""Small LIBERO demonstration files, and a check of what `import-libero` made of them.

    python libero_hdf5.py write OUT.hdf5 BENCHMARK TASK [--demos 2] [--steps 20]
    python libero_hdf5.py check OUT.hdf5 DATA_DIR

`write` drives the task's env with a fixed, slowly turning action pattern from init states
0..N-1 and saves it in the layout of LIBERO's `*_demo.hdf5` (robomimic style, as LIBERO's
scripts/create_dataset.py writes it): `data` with attrs `bddl_file_name`, `problem_info`,
`env_args`; `data/demo_i/{states, actions, rewards, dones, robot_states, obs/...}` with attrs
`num_samples`, `init_state`. `check` compares each demo's states and actions with the
imported dataset's `sim_state` and `action` tensors and prints one JSON line.
"""

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def write(path, benchmark, task_index, demos, steps):
    import h5py

    import libero_bridge

    env = libero_bridge.LiberoTaskEnv(benchmark, task_index, 128, ["agentview"], False, True)
    suite = libero_bridge._suite(benchmark)
    task = suite.get_task(task_index)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["bddl_file_name"] = os.path.join("bddl_files", task.problem_folder, task.bddl_file)
        data.attrs["problem_info"] = json.dumps({"problem_name": task.name, "language_instruction": task.language})
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": task.name})
        data.attrs["macros_image_convention"] = "opengl"
        for d in range(demos):
            env.reset(d, 7, True)
            states, actions, rgb, ee = [], [], [], []
            for t in range(steps):
                phase = 2 * np.pi * t / steps
                a = np.array([0.6 * np.cos(phase), 0.6 * np.sin(phase), -0.3, 0.0, 0.0, 0.1, -1.0 if t < steps // 2 else 1.0])
                states.append(env.env.sim.get_state().flatten().copy())
                rgb.append(env.obs["agentview_image"].copy())
                ee.append(env.obs["robot0_eef_pos"].copy())
                actions.append(a)
                env.step(a)
            g = data.create_group(f"demo_{d}")
            g.create_dataset("states", data=np.array(states))
            g.create_dataset("actions", data=np.array(actions))
            g.create_dataset("rewards", data=np.zeros(steps))
            g.create_dataset("dones", data=np.zeros(steps, dtype=np.uint8))
            g.create_dataset("robot_states", data=np.zeros((steps, 9)))
            g.create_dataset("obs/agentview_rgb", data=np.array(rgb))
            g.create_dataset("obs/ee_pos", data=np.array(ee))
            g.attrs["num_samples"] = steps
            g.attrs["init_state"] = states[0]
        data.attrs["num_demos"] = demos
        data.attrs["total"] = demos * steps


def check(path, data_dir):
    import h5py

    from read_dataset import load

    with open(os.path.join(data_dir, "dataset.json")) as f:
        info = json.load(f)
    out = {"demos": 0, "max_abs_state_diff": 0.0, "max_abs_action_diff": 0.0, "steps": []}
    with h5py.File(path, "r") as f:
        names = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))
        for ep in info["episodes"]:
            demo = ep["source"].split("#")[1]
            assert demo in names, (demo, names)
            tensors, _ = load(os.path.join(data_dir, "episodes", ep["key"] + ".safetensors"))
            g = f["data"][demo]
            out["demos"] += 1
            out["steps"].append(int(tensors["action"].shape[0]))
            out["max_abs_state_diff"] = max(out["max_abs_state_diff"], float(np.abs(tensors["sim_state"] - g["states"][()]).max()))
            out["max_abs_action_diff"] = max(out["max_abs_action_diff"], float(np.abs(tensors["action"] - g["actions"][()].astype(np.float32)).max()))
    print(json.dumps(out))


def main():
    args = sys.argv[1:]
    if len(args) >= 4 and args[0] == "write":
        demos = int(args[args.index("--demos") + 1]) if "--demos" in args else 2
        steps = int(args[args.index("--steps") + 1]) if "--steps" in args else 20
        write(args[1], args[2], int(args[3]), demos, steps)
    elif len(args) == 3 and args[0] == "check":
        check(args[1], args[2])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()

"""openpi's LIBERO client's episode sequence for one task, as its examples/libero/main.py runs it:
one OffScreenRenderEnv (256 px), `env.seed(7)` once, then per episode `env.reset()` (LIBERO's
default hard reset) and `set_init_state(init_states[k])`, then the wait steps with the dummy
action. Writes, for episodes 0..N-1, the observation the policy would first see into OUT:
`<camera>_<k>.rgb` (upright HxWx3 bytes) and `state.json` (eef pos, eef quat xyzw, gripper qpos
per episode), so tests/fixture_poses.rs can compare it with a geopredict-eval worker's
observation for the same init state.

    python openpi_sequence.py --benchmark libero_spatial --task 0 --episodes 3 --out DIR
"""

import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--benchmark", required=True)
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--wait-steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[args.benchmark]()
    task = suite.get_task(args.task)
    init_states = suite.get_task_init_states(args.task)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=256, camera_widths=256)
    env.seed(args.seed)
    os.makedirs(args.out, exist_ok=True)
    states = []
    for k in range(args.episodes):
        env.reset()
        obs = env.set_init_state(init_states[k])
        for _ in range(args.wait_steps):
            obs, _, _, _ = env.step([0.0] * 6 + [-1.0])
        for cam in ["agentview", "robot0_eye_in_hand"]:
            # OpenGL frames are bottom row first; the worker delivers them upright.
            frame = np.ascontiguousarray(obs[f"{cam}_image"][::-1])
            with open(os.path.join(args.out, f"{cam}_{k}.rgb"), "wb") as f:
                f.write(frame.tobytes())
        states.append({key: [float(x) for x in obs[f"robot0_{key}"]] for key in ["eef_pos", "eef_quat", "gripper_qpos"]})
    env.close()
    with open(os.path.join(args.out, "state.json"), "w") as f:
        json.dump(states, f)


if __name__ == "__main__":
    main()

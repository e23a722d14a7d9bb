"""The speed benchmark's baseline: a plain Python loop over the same LIBERO env, task, init
states, cameras and render settings that a geopredict-eval worker uses, with the zero action.

Prints one JSON line: env steps run and the stepping interval (env construction excluded),
measured exactly as geopredict-eval's records measure it.
"""

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--benchmark", required=True)
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--inits", type=int, nargs="+", required=True)
    ap.add_argument("--steps", type=int, required=True, help="policy steps per episode")
    ap.add_argument("--wait-steps", type=int, default=10)
    ap.add_argument("--render-size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[args.benchmark]()
    task = suite.get_task(args.task)
    init_states = suite.get_task_init_states(args.task)
    env = OffScreenRenderEnv(
        bddl_file_name=os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
        camera_names=["agentview", "robot0_eye_in_hand"],
        camera_heights=args.render_size,
        camera_widths=args.render_size,
        camera_depths=True,
        hard_reset=False,
    )
    wait = [0.0] * 6 + [-1.0]
    zero = [0.0] * 6 + [-1.0]
    steps = 0
    start = time.time()
    for k in args.inits:
        np.random.seed(args.seed)
        env.seed(args.seed)
        env.reset()
        env.sim.reset()
        for robot in env.env.robots:  # as the worker does: each episode from a fresh gripper command
            robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
        env.set_init_state(init_states[k])
        for _ in range(args.wait_steps):
            env.step(wait)
            steps += 1
        for _ in range(args.steps):
            _obs, _r, done, _info = env.step(zero)
            steps += 1
            if done:
                break
    end = time.time()
    print(json.dumps({"steps": steps, "start": start, "end": end}), flush=True)


if __name__ == "__main__":
    main()

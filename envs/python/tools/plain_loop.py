"""The speed benchmark's baselines: a plain Python loop over the same LIBERO env, task, init
states and render size that a geopredict-eval worker uses, with the zero action.

- `--mode openpi` (default): as openpi's LIBERO client runs (examples/libero/main.py): both
  cameras render at every step (robosuite's camera observables, RGB only), and every step's
  frames are turned and resized with padding to 224 px (Pillow, openpi's image_tools).
- `--mode read`: openpi's loop rendering and transforming only the frames its policy reads
  (every 5th step: camera observables enabled for that step alone, as RLinf's
  skip_intermediate_renders does), the floor of any harness that renders what is read.
- `--mode floor`: no cameras at all, the physics and controller alone.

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
    ap.add_argument("--mode", choices=["openpi", "read", "floor"], default="openpi")
    ap.add_argument("--replan", type=int, default=5, help="--mode read: the policy reads every N-th step")
    args = ap.parse_args()
    cameras = args.mode != "floor"

    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs.env_wrapper import ControlEnv
    from reference_transforms import resize_with_pad

    suite = benchmark.get_benchmark_dict()[args.benchmark]()
    task = suite.get_task(args.task)
    init_states = suite.get_task_init_states(args.task)
    # LIBERO's OffScreenRenderEnv is ControlEnv with an offscreen renderer.
    env = ControlEnv(
        bddl_file_name=os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
        has_renderer=False,
        has_offscreen_renderer=cameras,
        use_camera_obs=cameras,
        camera_names=["agentview", "robot0_eye_in_hand"],
        camera_heights=args.render_size,
        camera_widths=args.render_size,
        hard_reset=False,
    )

    camera_observables = [f"{c}_image" for c in ("agentview", "robot0_eye_in_hand")] if cameras else []

    def render_next(on):
        # `set_enabled` also resets the observable's timer: fine for timing, not for pixels.
        if args.mode == "read":
            for name in camera_observables:
                env.env._observables[name].set_enabled(on)

    def transform(obs):
        # openpi's client, at every policy step: rotate 180 degrees, resize with padding to 224.
        if cameras:
            for name in ("agentview_image", "robot0_eye_in_hand_image"):
                resize_with_pad(np.ascontiguousarray(obs[name][::-1, ::-1]), 224, 224)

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
        render_next(False)
        env.set_init_state(init_states[k])
        for i in range(args.wait_steps):  # openpi transforms no frame while objects settle
            render_next(i + 1 == args.wait_steps)
            env.step(wait)
            steps += 1
        for t in range(args.steps):
            read = args.mode != "read" or t % args.replan == args.replan - 1
            render_next(read)
            obs, _r, done, _info = env.step(zero)
            if read:
                transform(obs)
            steps += 1
            if done:
                break
    end = time.time()
    print(json.dumps({"steps": steps, "start": start, "end": end}), flush=True)


if __name__ == "__main__":
    main()

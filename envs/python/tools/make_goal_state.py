"""Writes an init state in which a LIBERO task's goal already holds, for success-detection tests.

Only `(on A B)` goals are supported: object A's free joint is placed just above B, the
simulation settles with the open-gripper no-op action, and the resulting MuJoCo state is saved
(a .npy [1, state_dim], the format of `geopredict-eval --init-states`). It fails loudly when the
goal does not hold after settling, so a test can never pass on a state that is not a success.

    python make_goal_state.py --benchmark libero_spatial --task 0 --init-state 0 --out goal.npy
"""

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--benchmark", required=True)
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--init-state", type=int, default=0)
    ap.add_argument("--settle-steps", type=int, default=20)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    from task_env import open_task_env

    suite, task, env = open_task_env(args.benchmark, args.task)
    env.seed(0)
    env.reset()
    env.set_init_state(suite.get_task_init_states(args.task)[args.init_state])
    inner = env.env
    goal = inner.parsed_problem["goal_state"]
    if len(goal) != 1 or goal[0][0].lower() != "on":
        sys.exit(f"error: only a single (on A B) goal is supported; {task.name} has {goal}")
    _, obj, target = goal[0]
    sim = inner.sim
    target_pos = sim.data.body_xpos[inner.obj_body_id[target]].copy()
    joint = inner.objects_dict[obj].joints[-1]
    qpos = sim.data.get_joint_qpos(joint).copy()
    qpos[:3] = target_pos + np.array([0.0, 0.0, 0.05])
    sim.data.set_joint_qpos(joint, qpos)
    sim.data.set_joint_qvel(joint, np.zeros(6))
    sim.forward()
    for _ in range(args.settle_steps):
        env.step([0, 0, 0, 0, 0, 0, -1])
    if not inner._check_success():
        sys.exit(f"error: {obj} placed on {target} but the goal of {task.name} does not hold")
    state = np.asarray(sim.get_state().flatten(), dtype=np.float64)[None, :]
    np.save(args.out, state)
    print(f"{args.out}: {obj} on {target}, state {state.shape}")
    env.close()


if __name__ == "__main__":
    main()

"""Draws fresh init states for a LIBERO task from its own placement sampler.

LIBERO's 50 init states per task are MuJoCo states saved right after `env.reset()` placed the
objects at random in their BDDL regions. This does the same with other seeds, so a policy
trained on some of the benchmark's states can be evaluated on many more it never saw, all from
the benchmark's distribution (a deterministic sampler has one episode per init state, and ten
held-out states are too few to tell 40 % from 60 %). The output is a .npy [N, state_dim], the
format of `geopredict-eval --init-states`. It fails loudly if a drawn state equals one of the
benchmark's (it would not be held out). The openpi protocol's fixture table still applies by
index (the file's state i gets the benchmark's placement i); LIBERO-object's table moves no
fixture, so there its fresh states are episodes exactly as openpi's client would run them.

    python make_init_states.py --benchmark libero_object --task 0 --n 50 --seed 1000 --out fresh.npy
"""

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

JOINT_NOISE = 0.02


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--benchmark", required=True)
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1000, help="state i is drawn with seed + i")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    from task_env import open_task_env

    suite, task, env = open_task_env(args.benchmark, args.task)
    known = np.asarray(suite.get_task_init_states(args.task))
    states = []
    for i in range(args.n):
        # robosuite's placement samplers draw from numpy's global RNG.
        np.random.seed(args.seed + i)
        env.seed(args.seed + i)
        env.reset()
        # The benchmark's states also perturb the arm's joints (robosuite's default
        # initialization noise, Gaussian, 0.02 rad), which LIBERO's env leaves off at reset.
        robot = env.env.robots[0]
        qpos = np.asarray(robot.init_qpos) + np.random.normal(0.0, JOINT_NOISE, len(robot.init_qpos))
        env.sim.data.qpos[robot._ref_joint_pos_indexes] = qpos
        env.sim.forward()
        state = np.asarray(env.sim.get_state().flatten(), dtype=known.dtype)
        if state.shape != known.shape[1:]:
            raise SystemExit(f"state {i} has shape {state.shape}; the benchmark's are {known.shape[1:]}")
        if np.min(np.abs(known - state).max(axis=1)) < 1e-9:
            raise SystemExit(f"state {i} (seed {args.seed + i}) equals a benchmark init state")
        states.append(state)
    env.close()
    out = np.stack(states)
    np.save(args.out, out)
    print(f"{args.out}: {out.shape[0]} init states of {args.benchmark} task {args.task}, seeds {args.seed}..{args.seed + args.n - 1}")


if __name__ == "__main__":
    main()

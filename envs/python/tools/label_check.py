"""Checks the DAgger labeller (`Expert.label`) on a real LIBERO-object env, render-free.

Two situations a policy puts the labeller in, each printed as one JSON line:
- `still`: the arm holds still, gripper open, far from the object. A plan on its own clock
  times out of approach (80 steps) and descend (40) and labels "close" where the arm is; the
  labeller must never label close there.
- `grasped`: the arm holds the object (driven there by the expert itself). A labeller that
  starts at that state (as one does when the policy made the grasp) must label lift with the
  gripper closed, not "open and approach".

Usage: label_check.py [STEPS]   (default 160 held-still steps)
"""

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import libero_bridge  # noqa: E402
import libero_expert  # noqa: E402

WAIT = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)


def fresh_env(env):
    env.reset(0, 7, True)
    for _ in range(10):
        env.step(WAIT)


def main():
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 160
    env = libero_bridge.LiberoTaskEnv("libero_object", 0, 16, [], False, True)

    fresh_env(env)
    labeller = libero_expert.Expert(env.env, seed=0)
    grippers, phases = [], []
    for _ in range(steps):
        label, phase = labeller.label()
        grippers.append(float(label[6]))
        phases.append(phase)
        env.step(WAIT)
    print(json.dumps({"still": {"steps": steps, "close_labels": sum(g > 0 for g in grippers),
                                "phases": sorted(set(phases))}}))

    fresh_env(env)
    driver = libero_expert.Expert(env.env, seed=0)
    for _ in range(200):
        if driver.phase == "lift" and driver.phase_steps >= 5:
            break
        env.step(driver.act()[1])
    labeller = libero_expert.Expert(env.env, seed=0)
    label, phase = labeller.label()
    print(json.dumps({"grasped": {"driver_phase": driver.phase, "phase": phase, "gripper": float(label[6])}}))


if __name__ == "__main__":
    main()

"""The RoboCasa adapter (envs/python/robocasa_bridge.py) on a plain robosuite scene with RoboCasa's
robot: robosuite 1.5's Lift with PandaOmron, its default HYBRID_MOBILE_BASE controller (OSC_POSE
arm in the base frame) and the protocol's cameras mounted where a kitchen mounts them, built by
the bridge's `make_plain_lift` as a RoboCasa worker builds it. Prints one
JSON object of what the harness relies on; tests/robocasa_adapter.rs asserts on it.

usage: robocasa_adapter_check.py ROOT
"""

import json
import os
import sys
import tomllib

import numpy as np

root = sys.argv[1]
sys.path.insert(0, os.path.join(root, "envs", "python"))
os.environ.setdefault("MUJOCO_GL", "egl")

import robocasa_bridge as rb  # noqa: E402
import robosuite  # noqa: E402

with open(os.path.join(root, "tasks", "robocasa.toml"), "rb") as f:
    protocol = tomllib.load(f)["protocol"]
robot_name = protocol["robot"]["1.0"]
cameras, depth_cameras, size = protocol["cameras"], protocol["depth_cameras"], protocol["image_size"]

# The worker's own construction of the plain scene (no kitchen assets here).
env, _controller = rb.make_plain_lift({
    "robot": robot_name, "robocasa_version": "1.0", "seed": 0,
    "scene": {"kind": "plain_lift", "camera_mounts": protocol["camera_mounts"]},
    "render_size": size, "cameras": cameras, "depth_cameras": depth_cameras,
})
obs = env.reset()
robot = env.robots[0]
start = rb.observe(env, obs, cameras, depth_cameras, size)
torso_joints = [env.sim.model.joint_name2id(j) for j in robot.robot_model.torso_joints] if hasattr(robot.robot_model, "torso_joints") else []
torso0 = env.sim.data.qpos[[env.sim.model.jnt_qposadr[j] for j in torso_joints]].copy()

# +x in the base frame at full command, gripper closing, for 15 control steps.
command = np.array([1.0, 0, 0, 0, 0, 0, 1.0])
action = rb.env_action(robot, command)
for _ in range(15):
    obs, _, _, _ = env.step(action)
end = rb.observe(env, obs, cameras, depth_cameras, size)
torso1 = env.sim.data.qpos[[env.sim.model.jnt_qposadr[j] for j in torso_joints]].copy()


try:
    rb.env_action(robot, np.zeros(6))
    bad_command_error = None
except ValueError as e:
    bad_command_error = str(e)


def pixel_of(cam, point):
    """Where a world point lands in a camera's OpenGL-order frame (row from the bottom), and its depth."""
    world_to_cam = np.linalg.inv(cam["cam_to_world"])
    p = world_to_cam @ np.append(point, 1.0)
    uvw = cam["intrinsics"] @ p[:3]
    return [float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2]), float(p[2])]


def camera_summary(cam):
    out = {"name": cam["name"], "rgb_shape": list(cam["rgb"].shape), "rgb_dtype": str(cam["rgb"].dtype),
           "rgb_std": float(cam["rgb"].std()), "fy": float(cam["intrinsics"][1, 1]),
           "eef_pixel": pixel_of(cam, end["keypoints"][-1])}
    if "depth" in cam:
        d = cam["depth"]
        out.update(depth_shape=list(d.shape), depth_min=float(d.min()), depth_max=float(d.max()))
    return out


print(json.dumps({
    "robosuite": robosuite.__version__,
    "robot": robot_name,
    "action_dim": int(env.action_dim),
    "action_split": {k: list(v) for k, v in robot._action_split_indexes.items()},
    "env_action": action.tolist(),
    "eef_delta_base": (end["eef_pos"] - start["eef_pos"]).tolist(),
    "base_moved": float(np.linalg.norm(end["base_pos"] - start["base_pos"])),
    "torso_moved": float(np.abs(torso1 - torso0).max()) if len(torso_joints) else None,
    "gripper_qpos": [start["gripper_qpos"].tolist(), end["gripper_qpos"].tolist()],
    "keypoints_shape": list(end["keypoints"].shape),
    "eef_keypoint_vs_obs": float(np.linalg.norm(end["keypoints"][-1] - obs[f"{robot.robot_model.naming_prefix}eef_pos"])),
    "cameras": [camera_summary(c) for c in end["cameras"]],
    "bad_command_error": bad_command_error,
}))

"""RoboCasa's side of the harness: how the policy's commands and observations map onto a robosuite
1.5 mobile manipulator (RoboCasa365's PandaOmron), the robot every RoboCasa kitchen drives.

Runs in the RoboCasa interpreter (robosuite 1.5, mujoco 3). The kitchen env itself needs the
user's RoboCasa install and its assets; everything here also works on a plain robosuite scene
with the same robot, controller and camera mounts, which is how it is tested on machines without
the kitchens (`tools/robocasa_adapter_check.py`).
"""

import numpy as np


def attach_cameras(worldbody, mounts):
    """Adds RoboCasa's robot-mounted cameras (`tasks/robocasa.toml` `[protocol.camera_mounts]`:
    name -> parent_body, pos, quat (w x y z), fovy) to a model's worldbody before it compiles,
    as a RoboCasa kitchen mounts them on the robot. A camera that exists already is left as is."""
    from robosuite.utils.mjcf_utils import find_elements, new_element

    for name, mount in mounts.items():
        if find_elements(root=worldbody, tags="camera", attribs={"name": name}, return_first=True) is not None:
            continue
        body = find_elements(root=worldbody, tags="body", attribs={"name": mount["parent_body"]}, return_first=True)
        if body is None:
            raise ValueError(f"camera {name}: the model has no body {mount['parent_body']!r} to mount it on")
        attribs = {"pos": " ".join(map(str, mount["pos"])), "quat": " ".join(map(str, mount["quat"])), "mode": "fixed"}
        if "fovy" in mount:
            attribs["fovy"] = str(mount["fovy"])
        body.append(new_element(tag="camera", name=name, **attribs))


def env_action(robot, arm_command):
    """The env's full action vector (12-D on PandaOmron) for a policy's 7-D arm command: the
    OSC_POSE delta (6) and the gripper (1) go to the arm's parts; base and torso are held
    (zero velocity, zero torso delta) and the base-mode flag stays at -1, arm mode. The layout
    comes from the robot's own composite controller, so it follows robosuite's part order
    (on PandaOmron: arm 0-6, torso 6, base 7-10, gripper 10, mode 11)."""
    arm_command = np.asarray(arm_command, dtype=np.float64)
    if arm_command.shape != (7,):
        raise ValueError(f"an arm command is 7 numbers (OSC_POSE delta and gripper), got shape {arm_command.shape}")
    arm = robot.arms[0]
    parts = {arm: arm_command[:6], f"{arm}_gripper": arm_command[6:]}
    for part, (start, end) in robot._action_split_indexes.items():
        if part not in parts:
            parts[part] = np.zeros(end - start)
    return robot.create_action_vector({**parts, "base_mode": -1.0})


def observe(env, obs, cameras, depth_cameras, size):
    """The harness's observation (the LIBERO bridge's layout): raw OpenGL-order frames, metric
    depth for `depth_cameras`, each camera's intrinsics and pose, the arm's state in the robot
    base's frame (what OSC_POSE with input_ref_frame=base commands), and 8 keypoints in the
    world frame (the 7 arm joint anchors and the end effector)."""
    from robosuite.utils import camera_utils as cu

    sim = env.sim
    cams = []
    for name in cameras:
        cam = {
            "name": name,
            "rgb": obs[f"{name}_image"],
            "intrinsics": cu.get_camera_intrinsic_matrix(sim, name, size, size),
            "cam_to_world": cu.get_camera_extrinsic_matrix(sim, name),
        }
        if name in depth_cameras:
            zbuf = obs[f"{name}_depth"]
            bad = ~((zbuf >= 0.0) & (zbuf <= 1.0))
            if bad.any():
                raise ValueError(f"camera {name}: {int(bad.sum())} depth-buffer values outside [0, 1] "
                                 f"(first {zbuf[bad][:4].tolist()}); the renderer returned a broken frame")
            cam["depth"] = np.ascontiguousarray(cu.get_real_depth_map(sim, zbuf), dtype=np.float32)
        cams.append(cam)
    robot = env.robots[0]
    prefix = robot.robot_model.naming_prefix
    joint_ids = [sim.model.joint_name2id(j) for j in robot.robot_joints]
    keypoints = np.concatenate([sim.data.xanchor[joint_ids], obs[f"{prefix}eef_pos"][None, :]], axis=0)
    return {
        "cameras": cams,
        "eef_pos": obs[f"{prefix}base_to_eef_pos"],
        "eef_quat": obs[f"{prefix}base_to_eef_quat"],
        "gripper_qpos": obs[f"{prefix}gripper_qpos"],
        "joint_pos": obs[f"{prefix}joint_pos"],
        "base_pos": obs[f"{prefix}base_pos"],
        "keypoints": np.ascontiguousarray(keypoints, dtype=np.float64),
    }

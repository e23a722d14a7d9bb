"""RoboCasa's side of the harness: how the policy's commands and observations map onto a robosuite
1.5 mobile manipulator (RoboCasa365's PandaOmron), the robot every RoboCasa kitchen drives.

Runs in the RoboCasa interpreter (robosuite 1.5, mujoco 3). The kitchen env itself needs the
user's RoboCasa install and its assets; everything here also works on a plain robosuite scene
with the same robot, controller and camera mounts, which is how it is tested on machines without
the kitchens (`tools/robocasa_adapter_check.py`).
"""

import json

import numpy as np


def package_versions():
    import bridge_common

    return bridge_common.package_versions(["robocasa", "robosuite", "mujoco", "numpy"])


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
    import bridge_common

    sim = env.sim
    cams = [bridge_common.read_camera(sim, obs, name, size, with_depth=name in depth_cameras) for name in cameras]
    robot = env.robots[0]
    prefix = robot.robot_model.naming_prefix
    joint_ids = [sim.model.joint_name2id(j) for j in robot.robot_joints]
    keypoints = np.concatenate([sim.data.xanchor[joint_ids], obs[f"{prefix}eef_pos"][None, :]], axis=0)
    return {
        "cameras": cams,
        # robosuite 1.5 reports some of these in float32; the worker reads float64.
        "eef_pos": np.asarray(obs[f"{prefix}base_to_eef_pos"], dtype=np.float64),
        "eef_quat": np.asarray(obs[f"{prefix}base_to_eef_quat"], dtype=np.float64),
        "gripper_qpos": np.asarray(obs[f"{prefix}gripper_qpos"], dtype=np.float64),
        "joint_pos": np.asarray(obs[f"{prefix}joint_pos"], dtype=np.float64),
        "base_pos": np.asarray(obs[f"{prefix}base_pos"], dtype=np.float64),
        "keypoints": np.ascontiguousarray(keypoints, dtype=np.float64),
        "sim_state": np.ascontiguousarray(sim.get_state().flatten(), dtype=np.float64),
    }


def controller_config(robot, robocasa_version):
    """The controller each RoboCasa version's own evaluation builds: v0.2's `create_eval_env` asks
    the robosuite of its day for OSC_POSE by name; v1.0 (robosuite >= 1.5.2, which no longer has
    that call) takes the robot's default composite controller, OSC_POSE on the arm in the base's
    frame with the base and torso parts beside it. Returns (config, how it was made)."""
    import robosuite

    if robocasa_version.startswith("0.") and hasattr(robosuite, "load_controller_config"):
        return robosuite.load_controller_config(default_controller="OSC_POSE"), "OSC_POSE"
    from robosuite.controllers import load_composite_controller_config

    return load_composite_controller_config(controller=None, robot=robot), "default composite (OSC_POSE arm)"


def _camera_kwargs(spec):
    size = spec["render_size"]
    return dict(
        camera_names=spec["cameras"],
        camera_widths=size,
        camera_heights=size,
        camera_depths=[c in spec["depth_cameras"] for c in spec["cameras"]],
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=True,
        ignore_done=True,
        # One env per trial, reset once: no sim rebuild inside it (robosuite 1.5's hard reset
        # returned partly unwritten depth frames on EGL here).
        hard_reset=False,
    )


def make_kitchen(spec):
    """The trial's RoboCasa kitchen: the installed version's task, its robot and controller, the
    protocol's cameras at its size with depth where asked, held-out object instances, no
    generative textures or camera randomisation, the trial's one (layout, style), seeded."""
    import robosuite
    import robocasa  # noqa: F401  (registers the kitchen tasks with robosuite)
    from robosuite.environments.base import REGISTERED_ENVS

    version = spec["robocasa_version"]
    name = spec["env_name"]
    if name not in REGISTERED_ENVS:
        raise ValueError(f"RoboCasa {version} has no task {name!r}; the harness maps the paper's v0.2 names to "
                         "v1.0's (tasks/robocasa.toml): reinstall RoboCasa v0.2 or v1.0")
    scene = spec["scene"]
    config, controller = controller_config(spec["robot"], version)
    kwargs = dict(
        env_name=name,
        robots=spec["robot"],
        controller_configs=config,
        use_object_obs=True,
        seed=spec["seed"],
        obj_instance_split=spec["obj_instance_split"],
        generative_textures="100p" if spec["generative_textures"] else None,
        randomize_cameras=spec["randomize_cameras"],
        layout_and_style_ids=[(scene["layout_id"], scene["style_id"])],
        translucent_robot=False,
        **_camera_kwargs(spec),
    )
    if spec.get("fixture_id"):
        from robocasa.models.fixtures import FixtureType

        kwargs["fixture_id"] = getattr(FixtureType, spec["fixture_id"])
    return robosuite.make(**kwargs), controller


def make_plain_lift(spec):
    """robosuite's Lift table with the protocol's robot, controller and camera mounts: what the
    adapter drives on machines without RoboCasa's kitchen assets."""
    from robosuite.environments.manipulation.lift import Lift

    mounts = spec["scene"]["camera_mounts"]

    class MountedLift(Lift):
        def _load_model(self):
            super()._load_model()
            attach_cameras(self.model.worldbody, mounts)

    config, controller = controller_config(spec["robot"], spec["robocasa_version"])
    env = MountedLift(robots=spec["robot"], controller_configs=config, seed=spec["seed"], **_camera_kwargs(spec))
    return env, controller


class RoboCasaTaskEnv:
    """One trial: the env built for it (`spec`, the JSON of envs/src/messages.rs `KitchenSpec`),
    reset once, stepped with 7-D arm commands; `done` is the task's `_check_success()`."""

    def __init__(self, spec_json):
        spec = json.loads(spec_json)
        self.spec = spec
        make = {"kitchen": make_kitchen, "plain_lift": make_plain_lift}[spec["scene"]["kind"]]
        self.env, self.controller = make(spec)
        self.obs = None

    def reset(self):
        """Places the trial's objects and robot; returns the episode's facts for its record."""
        self.obs = self.env.reset()
        if self.spec["scene"]["kind"] == "plain_lift":
            return {"lang": "lift the cube", "layout_id": None, "style_id": None,
                    "objects": [{"name": "cube", "category": "cube", "instance": "robosuite Lift cube"}],
                    "controller": self.controller, "action_dim": int(self.env.action_dim)}
        meta = self.env.get_ep_meta()
        objects = []
        for cfg in meta.get("object_cfgs", []):
            info = cfg.get("info") or {}
            path = info.get("mjcf_path", "")
            objects.append({"name": cfg["name"], "category": str(info.get("cat", "")),
                            "instance": path.split("/objects/")[-1] if path else ""})
        return {"lang": meta.get("lang", ""), "layout_id": int(meta["layout_id"]), "style_id": int(meta["style_id"]),
                "objects": objects, "controller": self.controller, "action_dim": int(self.env.action_dim)}

    def step(self, arm_command):
        self.obs, _reward, _done, _info = self.env.step(env_action(self.env.robots[0], arm_command))
        return bool(self.env._check_success())

    def observe(self):
        s = self.spec
        return observe(self.env, self.obs, s["cameras"], s["depth_cameras"], s["render_size"])

    def close(self):
        self.env.close()

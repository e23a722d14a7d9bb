"""A privileged scripted expert for LIBERO pick-and-place goals.

It runs inside the env worker, beside the env (envs/python/libero_bridge.py), and reads the
simulator directly: object geometry from the collision meshes, goal regions from their sites,
the gripper from its joints. The harness never sees this state; it sees actions, as from any
policy. Success is never decided here: the env's own `done` ends an episode.

The plan for a goal `In(obj, region)` or `On(obj, target)` is a closed-loop waypoint follower,
recomputed from the current state at every step:
approach above the grasp point -> descend -> close -> lift -> carry over the target -> lower ->
hold -> open -> retreat. Several such goals (libero_10) run one after another. A grasp that
did not lift the object is retried from a fresh approach.

Facts it relies on (robosuite 1.4, OSC_POSE): action dims 0-2 move the end effector about
1.25 cm per step at full deflection, so position deltas are saturated toward the waypoint
(error / 1.2 cm, clipped to +-1) rather than scaled by a small gain; the gripper command is -1
open, +1 close; objects settle during the wait steps, so geometry is read when the expert is
built (after them) and refreshed at every approach.
"""

import numpy as np

# Saturating gain: an error of this many metres gives a full (+-1) position command.
POS_FULL_SCALE = 0.012
# Rotation error (radians) that gives a full rotation command (OSC_POSE output max 0.5 rad).
ROT_FULL_SCALE = 0.25
OPEN, CLOSE = -1.0, 1.0
# Panda fingers open to ~8 cm; wider objects are grasped at their rim (bowls) or not at all.
MAX_GRASP_WIDTH = 0.075
# The open gripper seen from the grip site, along the closing axis (c) and across it (o):
# (c half-extent, o range, lowest z above the grip site). Measured from the Panda's
# collision geoms: the fingers reach 1 cm below the site, the hand starts 3.5 cm above it.
GRIPPER_PARTS = [(0.050, (-0.014, 0.014), -0.012), (0.105, (-0.030, 0.040), 0.033)]
# Clearance kept above anything under the gripper.
CLEARANCE = 0.006
# The cone descent (`cone=True`): the approach target's height above the grasp point is
# CONE_SLOPE x (horizontal error - CONE_TOL) plus CONE_ROT_SLOPE x (rotation error - 0.05 rad),
# capped at the approach height, so the arm descends only as fast as it centres.
CONE_SLOPE, CONE_TOL, CONE_ROT_SLOPE = 4.0, 0.004, 0.3
# Labelling a policy's states (`label`): the close label comes within this distance of the grasp
# point (a small policy's closed-loop precision is ~1-1.5 cm; the fingers centre a can from
# there), and descend falls back to approach beyond this horizontal error.
LABEL_CLOSE_TOL, LABEL_REAPPROACH_XY = 0.012, 0.02


class PlanError(ValueError):
    """The task has a goal this expert has no plan for."""


def parse_goals(env):
    """(predicate, object, target) triples of the task's goal, checked to be plannable."""
    goals = []
    for pred in env.parsed_problem["goal_state"]:
        name = pred[0].lower()
        if name in ("in", "on") and len(pred) == 3:
            goals.append((name, pred[1], pred[2]))
        else:
            raise PlanError(f"no expert plan for the goal predicate {pred}")
    if not goals:
        raise PlanError("the task has no goal predicates")
    return goals


def _subtree_bodies(model, root):
    ids = [root]
    for b in range(model.nbody):
        p = b
        while p != 0 and p != root:
            p = model.body_parentid[p]
        if p == root and b != root:
            ids.append(b)
    return ids


def collision_points(sim, body_id):
    """World-frame points bounding the collision geoms of a body and its children."""
    m, d = sim.model, sim.data
    bodies = set(_subtree_bodies(m, body_id))
    pts = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] not in bodies or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
            continue
        pos, mat = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
        gtype, size = m.geom_type[g], m.geom_size[g]
        if gtype == 7:  # mesh
            mid = m.geom_dataid[g]
            adr, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            local = m.mesh_vert[adr:adr + n]
        else:
            if gtype == 6:  # box
                half = size[:3]
            elif gtype == 5:  # cylinder
                half = np.array([size[0], size[0], size[1]])
            elif gtype == 3:  # capsule
                half = np.array([size[0], size[0], size[1] + size[0]])
            else:  # sphere, ellipsoid, plane: a cube of the first size
                half = np.array([size[0], size[0], size[0]]) if gtype == 2 else size[:3]
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
            local = corners * half
        pts.append(pos + local @ mat.T)
    if not pts:
        return d.body_xpos[body_id][None, :].copy()
    return np.concatenate(pts, axis=0)


class Box:
    """Axis-aligned world bounds of an object's collision geometry."""

    def __init__(self, pts):
        self.lo = pts.min(axis=0)
        self.hi = pts.max(axis=0)

    @property
    def centre(self):
        return (self.lo + self.hi) / 2

    @property
    def size(self):
        return self.hi - self.lo


def rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def narrow_axis(pts, body_mat):
    """Unit xy direction of an object's narrower horizontal extent, and the two extents.

    The object's own axes (its body frame) are used: the one nearest world z is up, the
    other two are horizontal, so a rotated box gives its true width, not its world AABB's.
    """
    up = int(np.argmax(np.abs(body_mat[2, :])))
    horizontal = [i for i in range(3) if i != up]
    extents, dirs = [], []
    for i in horizontal:
        axis = body_mat[:, i].copy()
        axis[2] = 0.0
        axis /= max(np.linalg.norm(axis), 1e-9)
        proj = pts[:, :2] @ axis[:2]
        extents.append(proj.max() - proj.min())
        dirs.append(axis[:2])
    k = int(np.argmin(extents))
    return dirs[k], extents[k], extents[1 - k]


def yaw_to(closing_xy, want_xy):
    """Rotation about z (in [-pi/2, pi/2]) taking the fingers' closing axis onto `want_xy`
    (either sign: closing along d or -d is the same grasp)."""
    a = np.arctan2(want_xy[1], want_xy[0]) - np.arctan2(closing_xy[1], closing_xy[0])
    return (a + np.pi / 2) % np.pi - np.pi / 2


def rotation_error(current, target):
    """Axis-angle vector (world frame) rotating `current` onto `target` (3x3 matrices)."""
    r = target @ current.T
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


class Expert:
    """Closed-loop pick-and-place expert for one episode of one LIBERO env.

    `noise_std` adds Gaussian noise to the executed position/rotation commands (DART); the
    clean command is still returned as the label. `randomize` draws the approach, carry and
    release heights and a small grasp offset per episode, so demonstrations differ beyond the
    init state. Both draw from `seed`, so an episode is reproducible. `gain` < 1 divides the
    full-scale errors by it: the saturated command becomes proportional within
    POS_FULL_SCALE / gain of a waypoint, so the arm slows down instead of overshooting (OSC
    reaches a commanded offset over several steps) and each label follows from the pose.
    `cone` merges approach and descend: the target sits above the grasp point by an amount
    that grows with the horizontal and rotation errors (CONE_*), and the fingers close once
    the grip site is within 6 mm of the grasp point. Every label of that phase is then a
    continuous function of the pose: off-centre means higher, not "keep descending", which
    is also what a policy's off-path states need as labels (DAgger).
    """

    def __init__(self, control_env, seed=0, noise_std=0.0, randomize=False, gain=1.0, cone=False, labelling=False):
        self.env = control_env.env  # the robosuite task env behind LIBERO's wrapper
        self.sim = self.env.sim
        self.goals = parse_goals(self.env)
        self.rng = np.random.default_rng(seed)
        self.noise_std = float(noise_std)
        self.randomize = bool(randomize)
        self.pos_full_scale = POS_FULL_SCALE / float(gain)
        self.rot_full_scale = ROT_FULL_SCALE / float(gain)
        self.cone = bool(cone)
        m = self.sim.model
        self.grip_site = m.site_name2id("gripper0_grip_site")
        self.finger_joints = [m.joint_name2id(n) for n in ("gripper0_finger_joint1", "gripper0_finger_joint2")]
        self.start_rot = self._eef_rot()  # gripper pointing down; grasps only turn it about z
        self.target_rot = self.start_rot
        self.goal_index = 0
        self.attempts = 0
        self.labelling = bool(labelling)  # (or the first `label`): the phase follows the state
        self._start_goal()

    # --- simulator reads -------------------------------------------------------------
    def _eef_pos(self):
        return self.sim.data.site_xpos[self.grip_site].copy()

    def _closing_axis(self):
        """World xy direction along which the fingers close."""
        m, d = self.sim.model, self.sim.data
        a = d.geom_xpos[m.geom_name2id("gripper0_finger1_pad_collision")]
        b = d.geom_xpos[m.geom_name2id("gripper0_finger2_pad_collision")]
        v = (b - a)[:2]
        return v / max(np.linalg.norm(v), 1e-9)

    def _eef_rot(self):
        return self.sim.data.site_xmat[self.grip_site].reshape(3, 3).copy()

    def _gripper_width(self):
        q = self.sim.data.qpos
        return float(sum(abs(q[self.sim.model.jnt_qposadr[j]]) for j in self.finger_joints))

    def _body_id(self, name):
        return self.env.obj_body_id[name]

    def _box(self, name):
        return Box(collision_points(self.sim, self._body_id(name)))

    def _scene_top(self, exclude):
        """Highest point of every object but `exclude`: the carry height clears it."""
        top = -np.inf
        for name in list(self.env.objects_dict):
            if name != exclude:
                top = max(top, self._box(name).hi[2])
        return top

    def _target_point(self, target):
        """Where the held object's centre goes (xy) and the surface it goes onto (z)."""
        if target in self.env.object_sites_dict:
            xy = self.sim.data.get_site_xpos(target)[:2].copy()
            region = self.env.object_sites_dict[target]
            parent = getattr(region, "parent_name", None)
            if parent in self.env.objects_dict or parent in getattr(self.env, "fixtures_dict", {}):
                surface = self._box(parent).hi[2] if parent in self.env.objects_dict else self.sim.data.get_site_xpos(target)[2]
            else:
                surface = self.sim.data.get_site_xpos(target)[2]
            return xy, surface
        box = self._box(target)
        return box.centre[:2].copy(), box.hi[2]

    # --- planning --------------------------------------------------------------------
    def _start_goal(self):
        pred, obj, target = self.goals[self.goal_index]
        self.pred, self.obj, self.target = pred, obj, target
        box = self._box(obj)
        r = self.rng if self.randomize else None
        jitter = (lambda lo, hi: r.uniform(lo, hi)) if r is not None else (lambda lo, hi: (lo + hi) / 2)
        pts = collision_points(self.sim, self._body_id(obj))
        body_mat = self.sim.data.body_xmat[self._body_id(obj)].reshape(3, 3)
        narrow_dir, narrow, wide = narrow_axis(pts, body_mat)
        closing = self._closing_axis()
        self.target_rot = self.start_rot
        obstacles = self._obstacle_points(obj)
        if narrow > MAX_GRASP_WIDTH:
            # A hollow object wider than the fingers (a bowl): pinch its wall where it
            # crosses the fingers' closing axis, on the side nearer the robot.
            # Of a few yaws and both sides, the wall point whose open gripper clears the
            # neighbours (a ramekin beside a bowl blocks the outer finger), nearer side first.
            rim_in = 0.014
            z = box.hi[2] - 0.02
            best = None
            for off in (0.0, 0.785, -0.785, 1.571):
                c2 = rot_z(off)[:2, :2] @ closing
                c = np.array([c2[0], c2[1], 0.0])
                proj = (pts - box.centre) @ c
                near = -1.0 if (box.centre - self._eef_pos()) @ c > 0 else 1.0
                for side in (near, -near):
                    half = proj.max() if side > 0 else -proj.min()
                    point = box.centre + side * (half - rim_in) * c
                    need = self._lowest_grip_z(point[:2], c2, obstacles)
                    cost = max(0.0, need - z) + 0.003 * abs(off) + (0.0 if side == near else 0.002)
                    if best is None or cost < best[0]:
                        best = (cost, off, point)
            _, off, grasp = best
            grasp[2] = z
            self.target_rot = rot_z(off) @ self.start_rot
        else:
            height = box.size[2]
            z = max(box.hi[2] - min(0.035, height * 0.5), box.lo[2] + 0.012)
            grasp = np.array([box.centre[0], box.centre[1], z])
            # Turn the fingers across the object's narrow side (any way for a round one), then
            # about that, to the yaw whose open gripper can go lowest among the neighbours.
            base = yaw_to(closing, narrow_dir) if wide > narrow * 1.15 else 0.0
            offsets = [0.0, 0.2, -0.2, 0.35, -0.35] if wide > narrow * 1.15 else [0.0, 0.4, -0.4, 0.8, -0.8, 1.57]
            best = None
            for off in offsets:
                yaw = base + off
                c = rot_z(yaw)[:2, :2] @ closing
                across = np.abs((pts[:, :2] - box.centre[:2]) @ c)
                if 2 * across.max() > MAX_GRASP_WIDTH and off != 0.0:
                    continue
                need = self._lowest_grip_z(grasp[:2], c, obstacles)
                cost = max(0.0, need - grasp[2]) + 0.01 * abs(off)
                if best is None or cost < best[0]:
                    best = (cost, yaw, need)
            _, yaw, need = best
            self.target_rot = rot_z(yaw) @ self.start_rot
            # Where a neighbour blocks the way down, grasp as low as clears it.
            grasp[2] = min(max(grasp[2], need), box.hi[2] - 0.008)
        grasp[:2] += np.array([jitter(-0.004, 0.004), jitter(-0.004, 0.004)]) if r is not None else 0.0
        self.grasp = grasp
        self.approach_h = jitter(0.06, 0.12)
        self.carry_clear = jitter(0.05, 0.10)
        self.release_clear = jitter(0.01, 0.03) if pred == "on" else jitter(0.02, 0.05)
        self.obj_z0 = box.centre[2]
        self.phase = "approach"
        self.phase_steps = 0
        self.hold_offset = None

    def _obstacle_points(self, exclude):
        """Collision points of every object and fixture but the one to grasp."""
        names = [n for n in list(self.env.objects_dict) + list(getattr(self.env, "fixtures_dict", {})) if n != exclude]
        pts = [collision_points(self.sim, self._body_id(n)) for n in names if n in self.env.obj_body_id]
        return np.concatenate(pts, axis=0) if pts else np.zeros((0, 3))

    def _lowest_grip_z(self, xy, closing, obstacles):
        """Lowest grip-site height at `xy` where the open gripper, closing along `closing`,
        touches none of `obstacles`."""
        if len(obstacles) == 0:
            return -np.inf
        rel = obstacles[:, :2] - xy
        c = rel @ closing
        o = rel @ np.array([-closing[1], closing[0]])
        need = -np.inf
        for half_c, (o_lo, o_hi), z_lo in GRIPPER_PARTS:
            under = (np.abs(c) < half_c + CLEARANCE) & (o > o_lo - CLEARANCE) & (o < o_hi + CLEARANCE)
            if under.any():
                need = max(need, obstacles[under, 2].max() - z_lo + CLEARANCE)
        return need

    def _set_phase(self, phase):
        self.phase = phase
        self.phase_steps = 0

    def _command(self, target_pos, gripper):
        err = target_pos - self._eef_pos()
        pos = np.clip(err / self.pos_full_scale, -1.0, 1.0)
        rot_err = rotation_error(self._eef_rot(), self.target_rot)
        self.rot_err = float(np.linalg.norm(rot_err))
        rot = np.clip(rot_err / self.rot_full_scale, -1.0, 1.0)
        return np.concatenate([pos, rot, [gripper]]), float(np.linalg.norm(err))

    def label(self):
        """DAgger: (label, phase), the clean action the expert would take at the state a policy
        reached and the phase it chose it in.

        Run on its own clock the plan mislabels a policy's states: it closes on a time-out
        wherever the arm is, and labels "open" while the policy already holds the object.
        Here the phase follows the state instead: a grasp the policy made (both finger pads
        on the object) skips to lift; descend returns to approach when the arm is off to the
        side; and the close label comes only at the grasp point (LABEL_CLOSE_TOL), never on a
        time-out. A closed, empty gripper keeps the approach's open label: let go, retry."""
        self.labelling = True
        self._follow()
        phase = self.phase
        return self.act()[0], phase

    def _follow(self):
        eef = self._eef_pos()
        if self.phase in ("approach", "descend", "close") and self._grasped():
            self._grasp_made(eef)
        elif self.phase == "descend" and np.linalg.norm(eef[:2] - self.grasp[:2]) > LABEL_REAPPROACH_XY:
            self._set_phase("approach")

    def act(self):
        """(label, executed): the clean expert action and the one to execute (7-D each). In a
        labelled episode (`label`) the phase first follows the state, on the expert's turns too."""
        if self.labelling:
            self._follow()
        label = self._act()
        executed = label.copy()
        if self.noise_std > 0:
            executed[:6] = np.clip(executed[:6] + self.rng.normal(0.0, self.noise_std, 6), -1.0, 1.0)
        # f32, as every policy's actions are: a dataset's f32 actions then replay exactly.
        return label.astype(np.float32).astype(np.float64), executed.astype(np.float32).astype(np.float64)

    def _act(self):
        self.phase_steps += 1
        eef = self._eef_pos()
        p = self.phase
        if p == "approach" and self.cone:
            return self._cone_approach(eef)
        if p == "approach":
            target = self.grasp + np.array([0, 0, self.approach_h])
            # Rise before crossing when low (never sweep through objects).
            if eef[2] < target[2] - 0.03 and np.linalg.norm(eef[:2] - target[:2]) > 0.03:
                target = np.array([eef[0], eef[1], target[2]])
            a, err = self._command(target, OPEN)
            if (err < 0.012 and self.rot_err < 0.08) or (self.phase_steps > 80 and not self.labelling):
                self._set_phase("descend")
            return a
        if p == "descend":
            a, err = self._command(self.grasp, OPEN)
            if self.labelling:
                if err < LABEL_CLOSE_TOL:
                    self._set_phase("close")
            elif (err < 0.006 and self.phase_steps > 2) or self.phase_steps > 40:
                self._set_phase("close")
            return a
        if p == "close":
            a, _ = self._command(self.grasp, CLOSE)
            if self.phase_steps >= 12:
                self._grasp_made(eef)
            return a
        if p == "lift":
            if self.carry_z is None:
                obj_lo = self._box(self.obj).lo[2]
                offset = eef[2] - obj_lo  # grip above the held object's bottom
                _, surface = self._target_point(self.target)
                clear = max(self._scene_top(self.obj), surface) + self.carry_clear
                # Always up first: an object on a fixture (a cabinet) may start above them all.
                self.carry_z = max(clear + offset, eef[2] + 0.05)
            target = np.array([self.grasp[0], self.grasp[1], self.carry_z])
            a, err = self._command(target, CLOSE)
            if self.phase_steps > 8 and not self._holding(eef):
                return self._regrasp()
            if abs(target[2] - eef[2]) < 0.015 or self.phase_steps > 60:
                self._set_phase("carry")
            return a
        if p == "carry":
            xy, _ = self._target_point(self.target)
            held = self._box(self.obj).centre
            offset = eef[:2] - held[:2]  # keep tracking where the object hangs
            target = np.array([xy[0] + offset[0], xy[1] + offset[1], self.carry_z])
            a, err = self._command(target, CLOSE)
            if not self._holding(eef):
                return self._regrasp()
            if err < 0.008 or self.phase_steps > 100:
                self._set_phase("lower")
            return a
        if p == "lower":
            if not self._holding(eef):
                return self._regrasp()
            xy, surface = self._target_point(self.target)
            box = self._box(self.obj)
            offset = eef - np.array([box.centre[0], box.centre[1], box.lo[2]])
            target = np.array([xy[0] + offset[0], xy[1] + offset[1], surface + self.release_clear + offset[2]])
            a, err = self._command(target, CLOSE)
            if err < 0.006 or self.phase_steps > 60:
                self.release_at = target
                self._set_phase("hold")
            return a
        if p == "hold":
            a, _ = self._command(self.release_at, CLOSE)
            if self.phase_steps >= 3:
                self._set_phase("open")
            return a
        if p == "open":
            a, _ = self._command(self.release_at, OPEN)
            if self.phase_steps >= 8:
                self._set_phase("retreat")
            return a
        if p == "retreat":
            target = self.release_at + np.array([0, 0, 0.10])
            a, err = self._command(target, OPEN)
            if err < 0.02 or self.phase_steps > 30:
                if self.goal_index + 1 < len(self.goals):
                    self.goal_index += 1
                    self.attempts = 0
                    self._start_goal()
                else:
                    self._set_phase("done")
            return a
        # done: hold still with the gripper open and let the env's check decide.
        a, _ = self._command(self.release_at + np.array([0, 0, 0.10]), OPEN)
        return a

    def _cone_approach(self, eef):
        dxy = float(np.linalg.norm(eef[:2] - self.grasp[:2]))
        rot = float(np.linalg.norm(rotation_error(self._eef_rot(), self.target_rot)))
        above = CONE_SLOPE * max(0.0, dxy - CONE_TOL) + CONE_ROT_SLOPE * max(0.0, rot - 0.05)
        target = self.grasp + np.array([0, 0, min(self.approach_h, above)])
        # Rise before crossing when low (never sweep through objects).
        if eef[2] < target[2] - 0.03 and dxy > 0.03:
            target = np.array([eef[0], eef[1], target[2]])
        a, err = self._command(target, OPEN)
        tol = LABEL_CLOSE_TOL if self.labelling else 0.006
        at_grasp = np.linalg.norm(eef - self.grasp) < tol and self.rot_err < 0.08
        if at_grasp or (self.phase_steps > 120 and not self.labelling):
            self._set_phase("close")
        return a

    def _grasp_made(self, eef):
        self.carry_z = None
        self.grip_offset = self._box(self.obj).centre - eef  # where the object hangs
        self._set_phase("lift")

    def _grasped(self):
        """Both finger pads touch the object (robosuite's grasp check)."""
        env = self.env
        return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=env.objects_dict[self.obj]))

    def _holding(self, eef):
        """The object still hangs where it hung when the fingers closed (within 3 cm)."""
        offset = self._box(self.obj).centre - eef
        return float(np.linalg.norm(offset - self.grip_offset)) < 0.03

    def _regrasp(self):
        self.attempts += 1
        self._start_goal()
        return self._command(self._eef_pos() + np.array([0, 0, 0.05]), OPEN)[0]

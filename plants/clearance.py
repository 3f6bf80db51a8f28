"""Robot-target clearance for plants that pose the collision shapes (kinematic plants), asking
pybullet only about the link pairs that can have come near.

Clearance is the smallest distance over pairs (robot link, target link) of rigid shapes. Between two
configurations a pair's distance changes by no more than the farthest its points have moved, and
that is bounded from the configurations alone. For robot link l and target link m:

    |dp_base| + R_base,l * angle(base) + sum_i R_i,l |dq_i| + sum_f |df| + |dp_target| + R_target,m * angle(target)

where R_base,l bounds the distance of l's points from the base frame, R_i,l their distance from
joint i (zero unless l is beyond joint i; the bound follows the chain's link lengths, sliding joints
at full travel, so it holds in every configuration), the fingers f slide, and R_target,m bounds m's
points from the target frame. After an exact query of a pair at distance d, later configurations
within the bound of d cannot make that pair touch, and those within d - CLEARANCE_CAP_M of it keep
it at or beyond the cap: no query is needed. The skipped queries change no answer.

A link held rigidly by the end-effector frame (up to the sliding fingers) has a second bound when
the EE frame's pose is known (a run's series): |dp_ee| + R_ee,l * angle(ee) + sum_f |df|, far
tighter than the chain's while the joints move together to carry the EE slowly (the approach).
The series checks those poses against the model at every row it poses, and falls back to the
chain's bound for the whole series if they disagree.
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path

import numpy as np

from plants.base import CLEARANCE_CAP_M, Truth
from plants.description import RobotDescription
from plants.quiet_pybullet import pybullet as pb
from plants.scene import Scene

LOOK_M = 3 * CLEARANCE_CAP_M  # exact queries look this far, so that far pairs skip many steps
_ROUNDING_M = 1e-9  # kept off every bound: the sums are floating point
_TOUCH, _VALUE = 1, 2  # what a row of a series asks: whether the shapes touch, or the clearance itself
# reach weights by geometry (the URDF files as they are, the links and joints): they depend on the shapes
# alone, and finding them costs as much as a tenth of a compiled run
_WEIGHTS: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
# how closely given EE poses must match the model's (m, rad); the bound allows for that much at both ends
# of every step. A plant FMU's forward kinematics and pybullet's agree to about 2e-8 (pybullet keeps a
# URDF's origins in single precision).
EE_AGREEMENT = 1e-6


class _EeDisagrees(Exception):
    """The EE poses given to a series are not the model's: its EE bound does not hold."""


def quaternion_angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angles (rad) between rows of xyzw quaternions, accurate near zero."""
    sign = np.where(np.sum(a * b, axis=1) < 0, -1.0, 1.0)
    chord = np.linalg.norm(b * sign[:, None] - a, axis=1)
    return 4 * np.arcsin(np.minimum(1.0, chord / 2))


def _next_marked(mask: np.ndarray) -> np.ndarray:
    """For each row (and one past the end), the first marked row at or after it; len(mask) if none."""
    n = len(mask)
    index = np.where(mask, np.arange(n), n)
    return np.append(np.minimum.accumulate(index[::-1])[::-1], n)


class Clearance:
    """Clearance of one robot and target in a scene, from configuration vectors (see `state`)."""

    def __init__(self, scene: Scene, robot: RobotDescription):
        self.scene, self.robot = scene, robot
        self.joints = tuple(robot.arm_joints) + tuple(robot.finger_joints)
        self.pairs = [(a, b) for a in scene.robot.colliding_links for b in scene.target.colliding_links]
        self._joint_indices = [scene.robot.joints[name] for name in self.joints]
        self._pair_robot = np.array([scene.robot.colliding_links.index(a) for a, _ in self.pairs])
        self._pair_target = np.array([scene.target.colliding_links.index(b) for _, b in self.pairs])
        self._target_placed: list[float] | None = None  # the target pose the scene holds (only this class moves it)
        self._weights: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # found at the first query
        self.queries = 0  # link-pair queries made
        self.ee_disagreements = 0  # series whose EE poses were not the model's (answered by the chain's bound)
        self.reset()

    def reset(self) -> None:
        """Forget every pair's last distance (a new run)."""
        n = len(self.pairs)
        self._distance = np.full(n, -np.inf)  # each pair's last exact distance (up to LOOK_M) ...
        self._state = np.zeros((n, 14 + len(self.joints)))  # ... and the configuration it was found in

    def state(self, truth: Truth, joint_positions: np.ndarray) -> np.ndarray:
        """base position, base xyzw, joint positions (arm, then fingers), target position, target xyzw."""
        return np.concatenate([truth.base.position, truth.base.quat, joint_positions, truth.target.position,
                               truth.target.quat])

    def value(self, state: np.ndarray) -> float:
        """The clearance (m), 0 when touching, capped at CLEARANCE_CAP_M."""
        due = self._lower_bounds(state) < CLEARANCE_CAP_M
        return min(CLEARANCE_CAP_M, *self._query(state, np.flatnonzero(due))) if due.any() else CLEARANCE_CAP_M

    def touching(self, state: np.ndarray) -> bool:
        """Whether the clearance is 0; queries only the pairs the bound cannot clear."""
        due = np.flatnonzero(self._lower_bounds(state) <= 0.0)
        return bool(due.size) and min(self._query(state, due)) <= 0.0

    def series(self, states: np.ndarray, values_at: np.ndarray, touch_at: np.ndarray,
               ee_poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """For a run's configurations (rows of states): whether the shapes touch, at the rows where
        touch_at (a mask) asks, and the clearance at the rows values_at (indices) names. `ee_poses`
        (rows of EE frame position and xyzw quaternion, if known) tighten the bound of the links the
        EE holds.

        A pair's bound from one row to a later one is taken as the sum of its bounds between
        consecutive rows (never smaller than the direct bound), so the next row at which a pair needs
        a query is found by bisection."""
        if self._weights is None:
            self._weights = self._known_weights(states[0])
        if ee_poses is not None:
            try:
                return self._series(states, values_at, touch_at, ee_poses)
            except _EeDisagrees:
                self.ee_disagreements += 1
        return self._series(states, values_at, touch_at, None)

    def _series(self, states: np.ndarray, values_at: np.ndarray, touch_at: np.ndarray,
                ee_poses: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        n, n_pairs = len(states), len(self.pairs)
        travel = np.zeros((n_pairs, n))
        if n > 1:
            ee = None if ee_poses is None else (ee_poses[:-1], ee_poses[1:])
            travel[:, 1:] = np.cumsum(self._pair_motion(states[:-1], states[1:], ee), axis=0).T
        if ee_poses is not None:
            self._pose(states[0])
            self._check_ee(ee_poses[0])
        travel = travel.tolist()  # the loop below touches a few values per row: lists beat arrays there
        asks = np.zeros(n, dtype=np.int8)
        asks[touch_at] = _TOUCH
        asks[values_at] = _VALUE
        next_touch, next_value = _next_marked(asks >= _TOUCH).tolist(), _next_marked(asks == _VALUE).tolist()
        value_rows = (asks == _VALUE).tolist()
        distance = [-math.inf] * n_pairs  # each pair's last exact distance, and the row it was found at
        found_at = [0] * n_pairs
        due_at = [min(next_touch[0], next_value[0])] * n_pairs  # the next row each pair must be asked at
        touching = np.zeros(n, dtype=bool)
        values = np.full(n, CLEARANCE_CAP_M)
        pairs, link_clearance = self.pairs, self.scene.link_clearance
        while (k := min(due_at)) < n:
            due = sorted((distance[p] - _ROUNDING_M - (travel[p][k] - travel[p][found_at[p]]), p)
                         for p in range(n_pairs) if due_at[p] == k)  # the likeliest nearest pair first
            best, posed = math.inf, False
            for low, p in due:
                # a pair that cannot be nearer than one already measured, or shapes already found
                # touching, need no query
                if best > 0.0 and low < best and (value_rows[k] or low <= 0.0):
                    if not posed:
                        self._pose(states[k])
                        posed = True
                        if ee_poses is not None:
                            self._check_ee(ee_poses[k])
                    distance[p], found_at[p] = link_clearance(*pairs[p], LOOK_M), k
                    best = min(best, distance[p])
                    self.queries += 1
                # the pair's next row: where its travel since its last query reaches its distance
                # (a touch) or its distance less the cap (the value)
                t = travel[p]
                base, margin = t[found_at[p]], distance[p] - _ROUNDING_M
                at_touch = bisect.bisect_left(t, base + margin, k + 1)
                at_value = bisect.bisect_right(t, base + margin - CLEARANCE_CAP_M, k + 1)
                due_at[p] = min(next_touch[at_touch], next_value[at_value])
            touching[k], values[k] = best <= 0.0, min(best, CLEARANCE_CAP_M)
        return touching, values[values_at]

    def _lower_bounds(self, state: np.ndarray) -> np.ndarray:
        """Each pair's smallest possible distance in this configuration, from its last query."""
        if self._weights is None:
            self._weights = self._known_weights(state)
        links, target = self._link_motion(self._state, np.broadcast_to(state, self._state.shape))
        rows = np.arange(len(self.pairs))  # row p: from pair p's own last configuration
        return self._distance - _ROUNDING_M - links[rows, self._pair_robot] - target[rows, self._pair_target]

    def _pair_motion(self, a: np.ndarray, b: np.ndarray,
                     ee: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Bound on how far any point of each link pair moves between configurations a and b (rows),
        and the EE poses in them if known: one column per pair."""
        links, target = self._link_motion(a, b, ee)
        return links[:, self._pair_robot] + target[:, self._pair_target]

    def _link_motion(self, a: np.ndarray, b: np.ndarray,
                     ee: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on how far the points of each robot link, and of each target link, move between
        configurations a and b (rows; one column per link), and between EE poses a and b if given."""
        (robot_w, target_w, ee_w), nj = self._weights, len(self.joints)
        joints = np.abs(b[:, 7:7 + nj] - a[:, 7:7 + nj])
        links = (np.linalg.norm(b[:, 0:3] - a[:, 0:3], axis=1)[:, None]
                 + quaternion_angles(a[:, 3:7], b[:, 3:7])[:, None] * robot_w[0] + joints @ robot_w[1:])
        held = np.flatnonzero(np.isfinite(ee_w))
        if ee is not None and held.size:
            (ee_a, ee_b), n_arm = ee, len(self.robot.arm_joints)
            by_ee = (np.linalg.norm(ee_b[:, 0:3] - ee_a[:, 0:3], axis=1)[:, None]
                     + quaternion_angles(ee_a[:, 3:7], ee_b[:, 3:7])[:, None] * ee_w[held]
                     + joints[:, n_arm:] @ robot_w[1 + n_arm:, held] + 2 * EE_AGREEMENT * (1 + ee_w[held]))
            links[:, held] = np.minimum(links[:, held], by_ee)
        target = (np.linalg.norm(b[:, 7 + nj:10 + nj] - a[:, 7 + nj:10 + nj], axis=1)[:, None]
                  + quaternion_angles(a[:, 10 + nj:14 + nj], b[:, 10 + nj:14 + nj])[:, None] * target_w)
        return links, target

    def _query(self, state: np.ndarray, pairs: np.ndarray) -> list[float]:
        """Exact distances (up to LOOK_M) of these pairs in this configuration, remembered."""
        self._pose(state)
        link_clearance, all_pairs = self.scene.link_clearance, self.pairs
        distances = [link_clearance(*all_pairs[p], LOOK_M) for p in pairs.tolist()]
        self._distance[pairs] = distances
        self._state[pairs] = state
        self.queries += len(pairs)
        return distances

    def _check_ee(self, ee_pose: np.ndarray) -> None:
        """Raise _EeDisagrees unless the posed scene's EE frame is at ee_pose (position, xyzw)."""
        model, given = self.scene.poses(self.scene.robot, (self.robot.ee_link,)), ee_pose.tolist()
        sign = math.copysign(1.0, sum(a * b for a, b in zip(model[3:], given[3:], strict=True)))
        chord = math.dist(model[3:], [sign * v for v in given[3:]])  # the angle is 4 asin(chord / 2)
        if not (math.dist(model[:3], given[:3]) <= EE_AGREEMENT and 4 * math.asin(min(1.0, chord / 2)) <= EE_AGREEMENT):
            raise _EeDisagrees

    def _pose(self, state: np.ndarray) -> None:
        nj, scene = len(self.joints), self.scene
        values = state.tolist()
        scene.place(scene.robot, values[0:3], values[3:7], self._joint_indices, values[7:7 + nj])
        if values[7 + nj:] != self._target_placed:  # a target that has not moved stays where it is
            scene.place(scene.target, values[7 + nj:10 + nj], values[10 + nj:14 + nj], [], [])
            self._target_placed = values[7 + nj:]

    def _known_weights(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        files = tuple((str(f), f.stat().st_mtime_ns) for f in map(Path, (self.robot.urdf, self.robot.target_urdf)))
        key = (files, self.joints, self.scene.robot.root, tuple(self.scene.robot.colliding_links),
               tuple(self.scene.target.colliding_links))
        if key not in _WEIGHTS:
            _WEIGHTS[key] = self._reach_weights(state)
        return _WEIGHTS[key]

    def _reach_weights(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per robot link (columns): [R_base, R per joint (1 for sliding fingers beyond which it is)];
        per target link: R_target; per robot link: R_ee if the EE frame holds it (only fixed joints
        and fingers between them), else inf. From the scene posed at any state: the shapes are rigid."""
        self._pose(state)
        nj = len(self.joints)
        scene, c = self.scene, self.scene.client
        robot, target = scene.robot, scene.target
        origin = {link: np.array(scene.poses(robot, (name,))[:3]) for name, link in robot.links.items()}
        if robot.root == -1:
            origin[-1] = np.asarray(state[0:3], float)
        parent, edge = {}, {}
        for link in origin:
            if link >= 0:
                info = pb.getJointInfo(robot.uid, link, physicsClientId=c)
                parent[link] = info[16]
                slide = info[9] - info[8] if info[2] == pb.JOINT_PRISMATIC else 0.0  # its origin moves with it
                edge[link] = float(np.linalg.norm(origin[link] - origin[info[16]])) + abs(slide)

        def reach(top: int, link: int) -> float:
            """Largest distance from link `top`'s origin to a point of `link`, 0 unless `link` is below it."""
            path, m = 0.0, link
            while m != top and m in parent:
                path, m = path + edge[m], parent[m]
            return path + _farthest_corner(robot.uid, link, origin[link], c) if m == top else 0.0

        colliding = robot.colliding_links
        robot_w = np.zeros((1 + nj, len(colliding)))
        for col, link in enumerate(colliding):
            robot_w[0, col] = reach(robot.root, link)
            for row, name in enumerate(self.joints, start=1):
                below = reach(robot.joints[name], link)
                robot_w[row, col] = (1.0 if below else 0.0) if name in self.robot.finger_joints else below
        target_position = np.asarray(state[7 + nj:10 + nj], float)
        target_w = np.array([_farthest_corner(target.uid, link, target_position, c) for link in target.colliding_links])
        return robot_w, target_w, self._ee_reach(origin, parent)

    def _ee_reach(self, origin: dict[int, np.ndarray], parent: dict[int, int]) -> np.ndarray:
        """R_ee of each colliding robot link the EE frame holds (inf for the others): the farthest its
        points are from the EE frame's origin, with the fingers anywhere in their travel."""
        robot, c = self.scene.robot, self.scene.client
        ee = robot.links[self.robot.ee_link]

        def chain(link: int) -> list[int]:  # the link and its ancestors, up to the root
            out = [link]
            while out[-1] in parent:
                out.append(parent[out[-1]])
            return out

        reach = np.full(len(robot.colliding_links), np.inf)
        for col, link in enumerate(robot.colliding_links):
            up, down = chain(link), chain(ee)
            path = [m for m in up if m not in down] + [m for m in down if m not in up]  # each link's own joint
            info = [pb.getJointInfo(robot.uid, m, physicsClientId=c) for m in path]
            if all(i[2] == pb.JOINT_FIXED or i[1].decode() in self.robot.finger_joints for i in info):
                slides = sum(abs(i[9] - i[8]) for i in info if i[2] == pb.JOINT_PRISMATIC)
                reach[col] = _farthest_corner(robot.uid, link, origin[ee], c) + slides
        return reach


def _farthest_corner(uid: int, link: int, point: np.ndarray, client: int) -> float:
    """Distance from a point to the farthest corner of a link's bounding box (bounds its shapes)."""
    low, high = (np.array(v) for v in pb.getAABB(uid, link, physicsClientId=client))
    corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
    return float(np.linalg.norm(corners - point, axis=1).max())

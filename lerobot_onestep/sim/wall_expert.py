"""A scripted expert for Meta-World's reach-wall-v3 that takes one of three routes past the wall at random.

Meta-World's own reach-wall expert always goes the same way (straight at the goal, rising over the wall
when it gets close), so its demonstrations are unimodal. `MultiRouteWallExpert` draws a route per episode:
around the wall's left end, around its right end (both below the wall's top) or over its top, so that
demonstrations from the same start hold several distinct modes. `wall_route_label` tells from an
executed hand trajectory which route it took.

The wall, read from the MuJoCo model (`wall_box`): body "wall" at (0.1, 0.75, 0.06) holds one collision
box (class wall_col) of half-sizes (0.12, 0.01, 0.06), axis-aligned, so it occupies x in [-0.02, 0.22],
y in [0.74, 0.76] and z in [0, 0.12] (`REACH_WALL_BOX`). The hand starts at about (0, 0.6, 0.2) in front
of it (y < 0.74); the goal is drawn behind it, in x [-0.05, 0.05], y [0.85, 0.9], z [0.05, 0.3].

Positions are those of Meta-World's hand body (obs[:3]); its fingertips reach about 0.045 below it (the
tool centre point, `tcp_center`, which Meta-World's success test measures) and its finger pads stand
0.047 to either side of it in y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ROUTES = ("left", "right", "over")
SUPPORTED_TASKS = ("reach-wall-v3",)
# `wall_route_label`: clearance from the wall's box that counts as clearly past it.
ROUTE_MARGIN = 0.03


@dataclass(frozen=True)
class WallBox:
    """The axis-aligned box a wall occupies, in world coordinates (metres); its bottom is on the table."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    z_top: float

    @property
    def x_center(self) -> float:
        return 0.5 * (self.x_min + self.x_max)


# reach-wall-v3's wall as `wall_box` reads it from the model (a test checks the two agree).
REACH_WALL_BOX = WallBox(x_min=-0.02, x_max=0.22, y_min=0.74, y_max=0.76, z_top=0.12)


def wall_box(sawyer_env) -> WallBox:
    """The box of the collision geoms of body "wall" in a Meta-World env (`MetaWorldEnv._env`).

    Reads each geom's world position and half-sizes from the model after the last `mj_forward`; the
    geoms must be axis-aligned boxes, as in Meta-World's wall tasks.
    """
    import mujoco  # imported here: metaworld_env picks MuJoCo's GL backend before its first import

    model, data = sawyer_env.model, sawyer_env.data
    body = model.body("wall").id
    boxes = []
    for geom in np.flatnonzero(model.geom_bodyid == body):
        if model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0:
            continue  # visual only
        if model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_BOX:
            raise ValueError(f"Wall geom {geom} has MuJoCo geom type {model.geom_type[geom]}; expected a box.")
        if not np.allclose(data.geom_xmat[geom], np.eye(3).ravel()):
            raise ValueError(f"Wall geom {geom} is rotated ({data.geom_xmat[geom]}); expected an axis-aligned box.")
        center, half = data.geom_xpos[geom], model.geom_size[geom]
        boxes.append((center - half, center + half))
    if not boxes:
        raise ValueError("Body 'wall' has no collision geoms.")
    low = np.min([b[0] for b in boxes], axis=0)
    high = np.max([b[1] for b in boxes], axis=0)
    return WallBox(*(round(float(v), 6) for v in (low[0], high[0], low[1], high[1], high[2])))


class MultiRouteWallExpert:
    """Scripted reach-wall-v3 expert that passes the wall by a route drawn per episode.

    `reset(seed)` draws the route uniformly from `routes` with `np.random.default_rng(seed)`. Each route
    is two waypoints for the hand, one in front of the wall and one behind it, then the goal:
        left:  x = wall x_min - SIDE_CLEARANCE, z = wall top - LOW_DEPTH (around the end, below the top)
        right: x = wall x_max + SIDE_CLEARANCE, z = wall top - LOW_DEPTH
        over:  x = wall centre,                 z = wall top + OVER_CLEARANCE
    in front at y = y_min - Y_CLEARANCE, behind at y = y_max + Y_CLEARANCE; the last target puts the
    tool centre point (fingertips) on the goal. The hand moves with a proportional controller
    action = clip(GAIN * (target - hand), -1, 1) and takes the next waypoint once within
    WAYPOINT_TOLERANCE; Gaussian noise of std `noise` from the same generator is added to dx, dy, dz.
    The gripper command stays 0 (as in Meta-World's reach experts). The wall geometry comes from the
    env's model (`wall_box`), read at the first call after each `reset`.

    Args:
        task: The Meta-World task; only "reach-wall-v3".
        routes: Routes to draw from (a subset of ROUTES), e.g. ("left", "right") for two modes.
        noise: Standard deviation of the noise on the hand's motion commands.
    """

    SIDE_CLEARANCE = 0.08
    LOW_DEPTH = 0.03
    OVER_CLEARANCE = 0.1
    Y_CLEARANCE = 0.07
    GAIN = 10.0
    WAYPOINT_TOLERANCE = 0.02

    def __init__(self, task: str = "reach-wall-v3", routes: tuple[str, ...] = ROUTES, noise: float = 0.1):
        if task not in SUPPORTED_TASKS:
            raise ValueError(f"MultiRouteWallExpert task={task!r} is invalid: expected one of {SUPPORTED_TASKS}.")
        routes = tuple(routes)
        if not routes or any(route not in ROUTES for route in routes):
            raise ValueError(
                f"MultiRouteWallExpert routes={routes!r} is invalid: expected a non-empty subset of {ROUTES}."
            )
        if noise < 0:
            raise ValueError(f"MultiRouteWallExpert noise={noise} is invalid: expected >= 0.")
        self.task = task
        self.routes = routes
        self.noise = noise
        self.route: str | None = None
        self._next = 0
        self._wall: WallBox | None = None
        self._rng: np.random.Generator | None = None

    def reset(self, seed: int) -> None:
        """Pick this episode's route from `seed`."""
        self._rng = np.random.default_rng(seed)
        self.route = self.routes[int(self._rng.integers(len(self.routes)))]
        self._next = 0
        self._wall = None

    def waypoints(self, wall: WallBox, hand_goal: np.ndarray) -> list[np.ndarray]:
        """The hand's targets for this episode's route: in front of the wall, behind it, the goal."""
        if self.route == "over":
            x, z = wall.x_center, wall.z_top + self.OVER_CLEARANCE
        else:
            x = wall.x_min - self.SIDE_CLEARANCE if self.route == "left" else wall.x_max + self.SIDE_CLEARANCE
            z = wall.z_top - self.LOW_DEPTH
        return [
            np.array([x, wall.y_min - self.Y_CLEARANCE, z]),
            np.array([x, wall.y_max + self.Y_CLEARANCE, z]),
            hand_goal,
        ]

    def __call__(self, env) -> np.ndarray:
        """The (4,) float32 action (dx, dy, dz, grip) in [-1, 1] for a `MetaWorldEnv`'s current state."""
        if self._rng is None:
            raise RuntimeError("MultiRouteWallExpert.reset(seed) must be called before the expert acts.")
        env = env.unwrapped
        raw = env.raw_observation
        hand, goal = raw[:3], raw[36:39]
        # Meta-World's success test measures from the fingertips, below the hand body.
        hand_goal = goal + (hand - env._env.tcp_center)
        if self._wall is None:
            self._wall = wall_box(env._env)
        targets = self.waypoints(self._wall, hand_goal)
        while self._next < len(targets) - 1 and np.linalg.norm(targets[self._next] - hand) < self.WAYPOINT_TOLERANCE:
            self._next += 1
        delta = self.GAIN * (targets[self._next] - hand) + self.noise * self._rng.standard_normal(3)
        return np.clip(np.append(delta, 0.0), -1.0, 1.0).astype(np.float32)


def wall_route_label(hand_xyz: np.ndarray, wall: WallBox = REACH_WALL_BOX, margin: float = ROUTE_MARGIN) -> str:
    """Which way an executed hand trajectory passed the wall: "left", "right", "over" or "blend".

    The points at the wall are those with y in (wall.y_min - margin, wall.y_max + margin). Each is
    "left" if x < wall.x_min - margin, "right" if x > wall.x_max + margin, else "over" if
    z > wall.z_top + margin, else blocked (at or in the wall). The label is the points' common class if
    there is at least one such point and all of them share it, and "blend" otherwise: never reached the
    wall, pressed against it, or switched sides while passing it. The label says which route the
    trajectory committed to, not whether it succeeded.

    Args:
        hand_xyz: (T, 3) hand positions (obs[:3] of Meta-World's observation).
        wall: The wall's box (reach-wall-v3's by default).
        margin: Clearance from the wall that counts as clearly past it.
    """
    hand_xyz = np.asarray(hand_xyz, dtype=np.float64)
    if hand_xyz.ndim != 2 or hand_xyz.shape[1] != 3:
        raise ValueError(f"wall_route_label needs hand positions of shape (T, 3); got shape {hand_xyz.shape}.")
    x, y, z = hand_xyz.T
    at_wall = (y > wall.y_min - margin) & (y < wall.y_max + margin)
    if not at_wall.any():
        return "blend"
    x, z = x[at_wall], z[at_wall]
    classes = np.select(
        [x < wall.x_min - margin, x > wall.x_max + margin, z > wall.z_top + margin], ["left", "right", "over"], "blend"
    )
    first = str(classes[0])
    return first if np.all(classes == first) else "blend"

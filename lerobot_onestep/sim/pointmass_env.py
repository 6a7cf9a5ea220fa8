"""A 2-D point mass that must pass a round obstacle on the left or the right: a task with bimodal demos.

Meta-World's scripted experts are deterministic, so their demonstrations have one mode. Here every
episode starts at (nearly) the same point below an obstacle with the goal straight above it, and the
scripted expert (`PointMassExpert`) passes the obstacle on a side drawn at random per episode. The
demonstrations hold two equally likely modes for the same observation; the mean of the two (straight
ahead) runs into the obstacle, which ends the episode as a failure. `route_label`, `mode_commitment` and
`jerk` score executed trajectories: which mode a rollout committed to and how smooth it was.

Geometry (world units, y up): start (0, -1) with a uniform jitter of +-0.02 per coordinate, goal (0, 1)
reached within 0.1, obstacle a disc of radius 0.35 at the origin, arena [-1.5, 1.5]^2.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .configs import check_env_arguments
from .pointmass_config import (
    ACTION_DIM,
    ACTION_NAMES,
    AGENT_POS_DIM,
    CONTROL_FPS,
    ENV_STATE_DIM,
    ENV_STATE_NAMES,
    MAX_EPISODE_LENGTH,
    OBS_TYPES,
    ROBOT_TYPE,
    STATE_NAMES,
    TASKS,
)

__all__ = [
    "ACTION_DIM",
    "ACTION_NAMES",
    "AGENT_POS_DIM",
    "CONTROL_FPS",
    "ENV_STATE_DIM",
    "ENV_STATE_NAMES",
    "GOAL",
    "MAX_EPISODE_LENGTH",
    "OBSTACLE_CENTER",
    "OBSTACLE_RADIUS",
    "ROBOT_TYPE",
    "START",
    "STATE_NAMES",
    "PointMassEnv",
    "PointMassExpert",
    "jerk",
    "mode_commitment",
    "route_share_chance",
    "route_share_distance",
    "route_label",
]

START = np.array([0.0, -1.0])
GOAL = np.array([0.0, 1.0])
OBSTACLE_CENTER = np.array([0.0, 0.0])
OBSTACLE_RADIUS = 0.35
# Success radius around GOAL.
GOAL_RADIUS = 0.1
# Half-width of the uniform jitter added to START per coordinate at reset.
START_JITTER = 0.02
# Positions are clipped to the square [-ARENA_HALF_SIZE, ARENA_HALF_SIZE]^2.
ARENA_HALF_SIZE = 1.5
# Speed (units/s) of a unit action coordinate: 0.05 units per step at 10 Hz, so the ~2.4-unit detour
# around the obstacle takes about 50 steps.
MAX_SPEED = 0.5
DT = 1.0 / CONTROL_FPS
# Fraction of the previous velocity kept each step (a first-order lag on the velocity command).
VELOCITY_LAG = 0.3
# `route_label`: how far beyond the obstacle's centre line a pass must be to count as one side.
ROUTE_MARGIN = 0.1
ROUTES = ("left", "right")


class PointMassEnv(gym.Env):
    """A point in the plane driven by velocity commands past a round obstacle to a goal.

    Dynamics, with a = clip(action, -1, 1) and lag = VELOCITY_LAG (0.3):
        v_{t+1} = lag * v_t + (1 - lag) * MAX_SPEED * a
        p_{t+1} = clip(p_t + DT * v_{t+1}, arena)
    so a constant command settles to its velocity within a few steps; the velocity is part of the state
    (and of the observation).

    An episode ends (terminated) as a success on the step that brings the point within GOAL_RADIUS of
    GOAL, and as a failure (terminated, `is_success=False`, `info["collision"]=True`) on the step whose
    motion touches the obstacle: the point stops where its segment of motion meets the disc. Ending the
    episode at the first touch, rather than letting the point slide along the obstacle, makes mode
    averaging (driving straight at it) fail outright instead of merely slowly. Episodes are truncated
    after `episode_length` steps.

    Observations: "agent_pos" (2,) float32 position; "environment_state" (3,) float32: velocity
    (vx, vy) and clearance |p - OBSTACLE_CENTER| - OBSTACLE_RADIUS (the goal and obstacle never move, so
    they are not repeated in the observation). Actions: (2,) velocity command in [-1, 1].

    Args:
        task: Only "bimodal".
        obs_type: Only "state".
        episode_length: Truncation horizon, 1 to MAX_EPISODE_LENGTH.
        image_size: Unused (no camera observations); accepted because the env config passes it.
        camera_name: Unused; accepted because the env config passes it.
        render_size: Side of the frames `render()` returns.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}

    def __init__(
        self,
        task: str = "bimodal",
        obs_type: str = "state",
        episode_length: int = 100,
        image_size: int = 96,
        camera_name: str = "",
        render_size: int = 256,
    ):
        super().__init__()
        if task not in TASKS:
            raise ValueError(f"PointMassEnv task={task!r} is invalid: expected one of {TASKS}.")
        check_env_arguments("PointMassEnv", obs_type, OBS_TYPES, episode_length, MAX_EPISODE_LENGTH)
        if render_size < 1:
            raise ValueError(f"PointMassEnv render_size={render_size} is invalid: expected >= 1.")
        self.task = task
        self.task_description = "Move the point to the goal above the obstacle, passing the obstacle on either side."
        self.obs_type = obs_type
        self.image_size = image_size
        self.render_size = render_size
        self.render_mode = "rgb_array"
        # LeRobot's rollout reads the horizon from this attribute.
        self._max_episode_steps = episode_length

        self.observation_space = spaces.Dict(
            {
                "agent_pos": spaces.Box(-ARENA_HALF_SIZE, ARENA_HALF_SIZE, shape=(AGENT_POS_DIM,), dtype=np.float32),
                # Each velocity coordinate is a running mean of commands of at most MAX_SPEED.
                "environment_state": spaces.Box(
                    low=np.array([-MAX_SPEED, -MAX_SPEED, -OBSTACLE_RADIUS], dtype=np.float32),
                    high=np.array([MAX_SPEED, MAX_SPEED, 2 * ARENA_HALF_SIZE], dtype=np.float32),
                    dtype=np.float32,
                ),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

        self._position = START.copy()
        self._velocity = np.zeros(2)
        self._path = [self._position.copy()]
        self._elapsed_steps = 0

    @property
    def position(self) -> np.ndarray:
        """The point's true position (what the scripted expert reads)."""
        return self._position.copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._velocity.copy()

    def _observation(self) -> dict[str, np.ndarray]:
        clearance = np.linalg.norm(self._position - OBSTACLE_CENTER) - OBSTACLE_RADIUS
        return {
            "agent_pos": self._position.astype(np.float32),
            "environment_state": np.array([*self._velocity, clearance], dtype=np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._position = START + self.np_random.uniform(-START_JITTER, START_JITTER, size=2)
        self._velocity = np.zeros(2)
        self._path = [self._position.copy()]
        self._elapsed_steps = 0
        return self._observation(), {"is_success": False, "collision": False}

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"Expected an action of shape ({ACTION_DIM},); got {action.shape}.")
        self._velocity = VELOCITY_LAG * self._velocity + (1.0 - VELOCITY_LAG) * MAX_SPEED * np.clip(action, -1.0, 1.0)
        target = np.clip(self._position + DT * self._velocity, -ARENA_HALF_SIZE, ARENA_HALF_SIZE)
        touch = _first_touch(self._position, target)
        collision = touch is not None
        self._position = self._position + touch * (target - self._position) if collision else target
        self._path.append(self._position.copy())
        self._elapsed_steps += 1

        success = not collision and bool(np.linalg.norm(self._position - GOAL) <= GOAL_RADIUS)
        terminated = success or collision
        truncated = not terminated and self._elapsed_steps >= self._max_episode_steps
        info = {"is_success": success, "collision": collision}
        return self._observation(), float(success), terminated, truncated, info

    def render(self) -> np.ndarray:
        """A (render_size, render_size, 3) uint8 top-down view: obstacle grey, goal green, path blue, point red."""
        size = self.render_size
        # World coordinates of the pixel centres; row 0 is the top of the arena (y up).
        coords = (np.arange(size) + 0.5) / size * 2 * ARENA_HALF_SIZE - ARENA_HALF_SIZE
        x, y = np.meshgrid(coords, coords[::-1])
        image = np.full((size, size, 3), 245, dtype=np.uint8)

        def disc(center: np.ndarray, radius: float) -> np.ndarray:
            return (x - center[0]) ** 2 + (y - center[1]) ** 2 <= radius**2

        image[disc(OBSTACLE_CENTER, OBSTACLE_RADIUS)] = (110, 110, 110)
        image[disc(GOAL, GOAL_RADIUS)] = (60, 180, 75)
        dot = max(1.5 * 2 * ARENA_HALF_SIZE / size, 0.012)
        for point in self._path[:-1]:
            image[disc(point, dot)] = (70, 110, 230)
        image[disc(self._position, 0.05)] = (220, 40, 40)
        return image

    def close(self):
        pass


def _first_touch(start: np.ndarray, end: np.ndarray) -> float | None:
    """Fraction s in [0, 1] of the segment start -> end where it first meets the obstacle disc, or None.

    Solves |f + s d|^2 = R^2 for the smaller root, with f = start - centre and d = end - start.
    """
    f, d = start - OBSTACLE_CENTER, end - start
    c = f @ f - OBSTACLE_RADIUS**2
    if c <= 0.0:
        return 0.0
    a, b = d @ d, 2.0 * (f @ d)
    discriminant = b * b - 4.0 * a * c
    if a == 0.0 or discriminant < 0.0:
        return None
    s = (-b - np.sqrt(discriminant)) / (2.0 * a)
    return float(s) if 0.0 <= s <= 1.0 else None


class PointMassExpert:
    """Scripted expert: passes the obstacle on a side drawn per episode, through two waypoints beside it.

    `reset(seed)` draws, from `np.random.default_rng(seed)`, the side ("left" or "right", 50/50) and the
    lateral distance of the waypoints from the obstacle's centre line (uniform in
    [OBSTACLE_RADIUS + 0.15, OBSTACLE_RADIUS + 0.3]). The path runs START -> (+-lateral, -0.3) ->
    (+-lateral, 0.3) -> GOAL: unit-speed commands towards the current waypoint (slower within one step
    of it), the next waypoint taken once within 0.1, plus Gaussian action noise of std `noise` drawn from
    the same generator.

    Args:
        noise: Standard deviation of the noise added to each action coordinate before clipping to [-1, 1].
    """

    WAYPOINT_TOLERANCE = 0.1
    WAYPOINT_Y = 0.3

    def __init__(self, noise: float = 0.1):
        if noise < 0:
            raise ValueError(f"PointMassExpert noise={noise} is invalid: expected >= 0.")
        self.noise = noise
        self.route: str | None = None
        self.waypoints: list[np.ndarray] = []
        self._next = 0
        self._rng: np.random.Generator | None = None

    def reset(self, seed: int) -> None:
        """Pick this episode's route and waypoints from `seed`."""
        self._rng = np.random.default_rng(seed)
        self.route = ROUTES[int(self._rng.random() >= 0.5)]
        side = -1.0 if self.route == "left" else 1.0
        lateral = OBSTACLE_RADIUS + self._rng.uniform(0.15, 0.3)
        center_x, center_y = OBSTACLE_CENTER
        self.waypoints = [
            np.array([center_x + side * lateral, center_y - self.WAYPOINT_Y]),
            np.array([center_x + side * lateral, center_y + self.WAYPOINT_Y]),
            GOAL.copy(),
        ]
        self._next = 0

    def __call__(self, env: PointMassEnv) -> np.ndarray:
        """The (2,) float32 action in [-1, 1] for the env's current position."""
        if self._rng is None:
            raise RuntimeError("PointMassExpert.reset(seed) must be called before the expert acts.")
        position = np.asarray(env.unwrapped.position)
        while (
            self._next < len(self.waypoints) - 1
            and np.linalg.norm(self.waypoints[self._next] - position) < self.WAYPOINT_TOLERANCE
        ):
            self._next += 1
        offset = self.waypoints[self._next] - position
        # Unit speed, scaled down when the waypoint is less than one full-speed step away.
        action = offset / max(np.linalg.norm(offset), MAX_SPEED * DT)
        action = action + self.noise * self._rng.standard_normal(2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


# ========= trajectory metrics =========


def route_label(xy: np.ndarray, margin: float = ROUTE_MARGIN) -> str:
    """Which side of the obstacle an executed trajectory passed: "left", "right" or "blend".

    The points at the obstacle's level are those with |y - OBSTACLE_CENTER[1]| < OBSTACLE_RADIUS. The
    label is "left" if there is at least one such point and all of them have x < OBSTACLE_CENTER[0] -
    margin, "right" if all have x > OBSTACLE_CENTER[0] + margin, and "blend" otherwise: no point at the
    obstacle's level (stalled or stopped below it, e.g. by touching its bottom), a point within `margin`
    of the centre line at that level (into or through the obstacle), or points on both sides. The label
    says which mode the trajectory committed to, not whether it succeeded.

    Args:
        xy: (T, 2) positions.
        margin: Distance from the obstacle's centre line that counts as clearly on one side.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"route_label needs positions of shape (T, 2); got shape {xy.shape}.")
    level = np.abs(xy[:, 1] - OBSTACLE_CENTER[1]) < OBSTACLE_RADIUS
    if not level.any():
        return "blend"
    x = xy[level, 0] - OBSTACLE_CENTER[0]
    if np.all(x < -margin):
        return "left"
    if np.all(x > margin):
        return "right"
    return "blend"


def mode_commitment(labels, routes=ROUTES) -> float:
    """Fraction of route labels that commit to a mode, i.e. are one of `routes` (the point mass's "left" and
    "right" by default; the wall task also has "over"); anything else, e.g. "blend", does not."""
    labels = list(labels)
    if not labels:
        raise ValueError("mode_commitment needs at least one label; got none.")
    return sum(label in routes for label in labels) / len(labels)


def route_share_distance(counts, reference, routes=ROUTES) -> float | None:
    """How far the routes a policy committed to are from the demonstrations' mix of routes.

    The total-variation distance between the route shares among the committed rollouts (those on one
    of `routes`; blends are left out, `mode_commitment` counts them) and the shares in `reference`:

        d = 1/2 * sum_r | n_r / sum_r' n_r'  -  m_r / sum_r' m_r' |   over r in `routes`

    0 when the policy takes the routes as often as the demonstrations do, 1 - (demonstrations' share of
    its route) when it always takes one route: a policy that chooses one mode per observation (ACT with
    its latent at zero) scores high even when it always succeeds; one that samples the demonstrations'
    modes scores near 0. None when no rollout committed.

    Args:
        counts: Route label -> number of rollouts (labels outside `routes`, e.g. "blend", are ignored).
        reference: Route -> number of demonstrations (e.g. from the demos' `routes` record).
        routes: The task's routes.
    """
    committed = {r: int(counts.get(r, 0)) for r in routes}
    expected = {r: int(reference.get(r, 0)) for r in routes}
    if any(n < 0 for n in (*committed.values(), *expected.values())):
        raise ValueError(f"route_share_distance needs counts >= 0; got {dict(counts)} and {dict(reference)}.")
    n, m = sum(committed.values()), sum(expected.values())
    if m == 0:
        raise ValueError(f"route_share_distance needs reference counts on the routes {routes}; got {dict(reference)}.")
    if n == 0:
        return None
    return 0.5 * sum(abs(committed[r] / n - expected[r] / m) for r in routes)


# `route_share_chance` enumerates every split of the rollouts among the routes; it refuses more splits than this.
ROUTE_SHARE_CHANCE_MAX_SPLITS = 2_000_000


def route_share_chance(reference, n: int, routes=ROUTES, quantile: float = 0.95) -> tuple[float, float]:
    """The route-share distance that chance alone gives a policy which samples the demonstrations' mix exactly.

    With `n` committed rollouts, each on route r with probability p_r = m_r / sum_r' m_r' (the shares in
    `reference`), the counts (n_r) are multinomial(n, p) and `route_share_distance` of them is

        d = 1/2 * sum_r | n_r / n - p_r |,

    which is above 0 from sampling alone. The distribution of d is computed exactly, summing the
    multinomial probability n! / prod_r n_r! * prod_r p_r^n_r over every split of the n rollouts. A
    policy's distance well inside this range is no evidence that its mix differs from the demonstrations';
    one above the `quantile` is (at level 1 - `quantile`).

    Args:
        reference: Route -> number of demonstrations (labels outside `routes` are ignored).
        n: Number of committed rollouts (> 0), e.g. the episodes less the blends.
        routes: The task's routes.
        quantile: Which quantile of d to return, in (0, 1].

    Returns:
        (mean of d, its `quantile`-quantile): the smallest d whose cumulative probability reaches `quantile`.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"route_share_chance needs a number of committed rollouts n >= 1; got {n!r}.")
    if not 0 < quantile <= 1:
        raise ValueError(f"route_share_chance needs a quantile in (0, 1]; got {quantile!r}.")
    counts = np.array([int(reference.get(r, 0)) for r in routes], dtype=np.float64)
    if (counts < 0).any() or counts.sum() == 0:
        raise ValueError(f"route_share_chance needs reference counts >= 0 on the routes {routes}; got {dict(reference)}.")
    p = counts / counts.sum()
    n = int(n)
    k = len(routes)
    splits = math.comb(n + k - 1, k - 1)
    if splits > ROUTE_SHARE_CHANCE_MAX_SPLITS:
        raise ValueError(
            f"route_share_chance would enumerate {splits} splits of {n} rollouts among {k} routes, over its limit "
            f"of {ROUTE_SHARE_CHANCE_MAX_SPLITS}."
        )
    # Every split (n_1, ..., n_k) with sum n: the first k - 1 counts nested, the last one what is left.
    split = np.zeros((1, 0), dtype=np.int64)
    for _ in range(k - 1):
        left = n - split.sum(axis=1)
        split = np.concatenate(
            [np.column_stack([np.repeat(split[i : i + 1], left[i] + 1, axis=0), np.arange(left[i] + 1)])
             for i in range(len(split))]
        )
    split = np.column_stack([split, n - split.sum(axis=1)])
    with np.errstate(divide="ignore", invalid="ignore"):
        log_p = np.where(split > 0, split * np.log(p), 0.0)  # 0 * log 0 = 0; a count on a p = 0 route is -inf
    lgamma = np.vectorize(math.lgamma)
    log_pmf = math.lgamma(n + 1) - lgamma(split + 1.0).sum(axis=1) + log_p.sum(axis=1)
    weight = np.exp(log_pmf)
    distance = 0.5 * np.abs(split / n - p).sum(axis=1)
    order = np.argsort(distance, kind="stable")
    cumulative = np.cumsum(weight[order])
    at = min(int(np.searchsorted(cumulative, quantile * cumulative[-1] * (1 - 1e-12))), len(order) - 1)
    return float(weight @ distance / weight.sum()), float(distance[order[at]])


def jerk(xy: np.ndarray, dt: float = DT) -> float:
    """Mean squared jerk of a trajectory from third finite differences: a measure of chatter.

        jerk = 1 / (T - 3) * sum_{t=0}^{T-4} || (x_{t+3} - 3 x_{t+2} + 3 x_{t+1} - x_t) / dt^3 ||^2

    (the squared norm sums the coordinates). For a cubic x(t) = c t^3 sampled every dt the third
    difference is exactly 6 c dt^3, so the value is (6 c)^2 per coordinate, whatever dt.

    Args:
        xy: (T, D) positions with T >= 4.
        dt: Time between samples, in seconds (DT, 0.1 s, for this env).
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[0] < 4:
        raise ValueError(f"jerk needs positions of shape (T, D) with T >= 4; got shape {xy.shape}.")
    if dt <= 0:
        raise ValueError(f"jerk dt={dt} is invalid: expected > 0.")
    third = np.diff(xy, n=3, axis=0) / dt**3
    return float(np.mean(np.sum(third**2, axis=1)))


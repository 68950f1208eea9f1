"""
Two continuous cart-pole tasks with known reward functions (registered in :mod:`sb3_mbrl.common.tasks`).

* ``sb3_mbrl/CartPoleContinuous-v0``: balancing, the continuous cart-pole of mbrl-lib's benchmarks
  (``mbrl.env.cartpole_continuous.CartPoleEnv``): classic CartPole dynamics with the force ``10 * action``.
* ``sb3_mbrl/CartPoleSwingUp-v0``: the swing-up task of PETS (https://arxiv.org/abs/1805.12114), with PETS's
  reward and observation layout and analytic rigid-body dynamics close to PETS's MuJoCo cart-pole.

Both ids are registered by :func:`register_cartpole_envs`, which importing ``sb3_mbrl.common.envs`` calls; without
that import, ``gym.make("sb3_mbrl.common.envs:sb3_mbrl/CartPoleSwingUp-v0")`` imports it on the fly.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_mbrl.common import tasks

CARTPOLE_CONTINUOUS_ID = "sb3_mbrl/CartPoleContinuous-v0"
CARTPOLE_SWINGUP_ID = "sb3_mbrl/CartPoleSwingUp-v0"


def render_cartpole(cart_x: float, pole_angle: float, pole_length: float, rail: float, size=(240, 480)) -> np.ndarray:
    """
    An RGB frame (``uint8``, ``(height, width, 3)``) of a cart on a rail with its pole, drawn with numpy only.

    :param cart_x: cart position (m)
    :param pole_angle: pole angle from upright, counter-clockwise positive (rad)
    :param pole_length: drawn pole length (m)
    :param rail: half-length of the drawn rail (m)
    :param size: ``(height, width)`` in pixels
    """
    height, width = size
    frame = np.full((height, width, 3), 255, dtype=np.uint8)
    scale = width / (2.0 * rail * 1.1)
    ground = int(height * 0.6)
    frame[ground, :] = (80, 80, 80)
    cx = int(width / 2 + cart_x * scale)
    half_w, half_h = int(0.25 * scale), int(0.12 * scale)
    frame[max(ground - half_h, 0) : ground + half_h, max(cx - half_w, 0) : max(cx + half_w, 0)] = (40, 40, 160)
    # the pole: points along the segment from the pivot
    t = np.linspace(0.0, 1.0, 200)[:, None]
    px = cx - t * pole_length * scale * math.sin(pole_angle)
    py = ground - half_h - t * pole_length * scale * math.cos(pole_angle)
    for dx in (-1, 0, 1):
        cols, rows = np.clip(px[:, 0] + dx, 0, width - 1).astype(int), np.clip(py[:, 0], 0, height - 1).astype(int)
        frame[rows, cols] = (200, 80, 40)
    return frame


class CartPoleContinuousEnv(gym.Env):
    """
    Cart-pole balancing with a continuous force, matching mbrl-lib 0.2.0's ``mbrl.env.cartpole_continuous``.

    Dynamics: Gymnasium's classic CartPole (cart 1 kg, pole 0.1 kg of half-length 0.5 m, g = 9.8, explicit Euler
    with ``tau = 0.02`` s), with the force ``10 * action`` for an action in ``Box(-1, 1, (1,))``. As in mbrl-lib,
    the action is not clipped: a value outside ``[-1, 1]`` is applied as is.

    Observation ``(x, x_dot, theta, theta_dot)`` (float32; the state itself is integrated in float64), theta in
    radians, 0 upright. Initial state uniform in ``[-0.05, 0.05]^4``.

    Reward 1 per step, the terminating step included; termination when ``|x| > 2.4`` or ``|theta| > 12`` degrees
    (:func:`sb3_mbrl.common.tasks.cartpole_continuous_termination`). Registered with a 200-step ``TimeLimit``.

    :param render_mode: None or ``"rgb_array"`` (a simple numpy drawing, e.g. for video recording)
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 50}

    gravity = 9.8
    masscart = 1.0
    masspole = 0.1
    length = 0.5  # half the pole's length
    force_mag = 10.0
    tau = 0.02

    def __init__(self, render_mode: str | None = None):
        super().__init__()
        self.render_mode = render_mode
        self.total_mass = self.masscart + self.masspole
        self.polemass_length = self.masspole * self.length
        self.x_threshold = tasks.CARTPOLE_X_THRESHOLD
        self.theta_threshold_radians = tasks.CARTPOLE_THETA_THRESHOLD
        # twice the thresholds, so that the terminating observation is still inside the space
        high = np.array(
            [2 * self.x_threshold, np.finfo(np.float32).max, 2 * self.theta_threshold_radians, np.finfo(np.float32).max],
            dtype=np.float32,
        )
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state: np.ndarray | None = None
        self._steps_beyond_terminated: int | None = None

    def _obs(self) -> np.ndarray:
        assert self.state is not None
        return self.state.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.state is not None, "Call reset() before step()."
        force = float(np.asarray(action, dtype=np.float64).reshape(-1)[0]) * self.force_mag
        x, x_dot, theta, theta_dot = self.state
        costheta, sintheta = math.cos(theta), math.sin(theta)
        # Florian (2007), "Correct equations for the dynamics of the cart-pole system", as in Gymnasium's CartPole
        temp = (force + self.polemass_length * theta_dot**2 * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * costheta**2 / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        # explicit Euler: positions with the old velocities
        x, theta = x + self.tau * x_dot, theta + self.tau * theta_dot
        x_dot, theta_dot = x_dot + self.tau * xacc, theta_dot + self.tau * thetaacc
        self.state = np.array([x, x_dot, theta, theta_dot], dtype=np.float64)

        terminated = bool(
            x < -self.x_threshold
            or x > self.x_threshold
            or theta < -self.theta_threshold_radians
            or theta > self.theta_threshold_radians
        )
        if not terminated:
            reward = 1.0
        elif self._steps_beyond_terminated is None:
            self._steps_beyond_terminated = 0
            reward = 1.0  # the pole just fell: this step still counts
        else:
            if self._steps_beyond_terminated == 0:
                gym.logger.warn("step() called after the episode terminated; call reset() first.")
            self._steps_beyond_terminated += 1
            reward = 0.0
        return self._obs(), reward, terminated, False, {}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        x, _, theta, _ = self.state
        return render_cartpole(float(x), -float(theta), 2 * self.length, self.x_threshold)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.state = self.np_random.uniform(low=-0.05, high=0.05, size=(4,)).astype(np.float64)
        self._steps_beyond_terminated = None
        return self._obs(), {}


class CartPoleSwingUpEnv(gym.Env):
    """
    Cart-pole swing-up, the cart-pole task of PETS (Chua et al., 2018): https://arxiv.org/abs/1805.12114

    Original environment: ``dmbrl/env/cartpole.py`` in https://github.com/kchua/handful-of-trials (MuJoCo).

    Observation ``(x, theta, x_dot, theta_dot)`` (float32), PETS's ``(qpos, qvel)`` layout: theta = 0 with the pole
    hanging down, theta = pi upright, not wrapped. The pole tip is at ``ee = (x - l sin(theta), -l cos(theta))``
    with ``l = 0.6`` m. Initial state: ``N(0, 0.1^2)`` noise on all four entries around the hanging rest state.

    Action ``u`` in ``Box(-3, 3, (1,))`` (PETS's actuator range); the applied force is ``100 * clip(u, -3, 3)`` N
    (PETS's motor gear). Reward (PETS, :func:`sb3_mbrl.common.tasks.cartpole_swingup_reward`), on the state after
    the step and the action as given::

        r = exp(-||ee - (0, l)||^2 / l^2) - 0.01 * u^2

    at most 1 (pole upright above the centre of the rail, no force). No termination; 200 steps (``TimeLimit``).

    Dynamics: this is an analytic re-implementation, not PETS's MuJoCo model. A cart of 10.5 kg with a uniform pole
    of 5.0 kg and length 0.6 m (about the masses MuJoCo infers from the geoms of PETS's model), viscous damping
    1.0 on the slider and on the hinge, g = 9.81, Lagrangian equations of motion integrated by RK4 with two
    0.02 s substeps per step (dt = 0.04 s, PETS's frame skip). The rail ends at ``|x| = 2.5`` m, where the cart
    stops (its velocity towards the end is zeroed), instead of MuJoCo's soft joint limit. Time scales therefore
    match PETS's task, but trajectories are not numerically identical to it.

    :param render_mode: None or ``"rgb_array"`` (a simple numpy drawing, e.g. for video recording)
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 25}

    pole_length = tasks.CARTPOLE_SWINGUP_POLE_LENGTH
    masscart = 10.5
    masspole = 5.0
    gravity = 9.81
    damping_cart = 1.0
    damping_pole = 1.0
    gear = 100.0
    action_limit = 3.0
    rail_limit = 2.5
    sim_dt = 0.02
    frame_skip = 2
    init_noise_std = 0.1

    def __init__(self, render_mode: str | None = None):
        super().__init__()
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(-self.action_limit, self.action_limit, shape=(1,), dtype=np.float32)
        self.dt = self.sim_dt * self.frame_skip
        self.state: np.ndarray | None = None

    def _derivatives(self, state: np.ndarray, force: float) -> np.ndarray:
        """Time derivative of ``(x, theta, x_dot, theta_dot)``, from the Lagrangian of cart + uniform rod."""
        _, theta, x_dot, theta_dot = state
        mass_c, mass_p = self.masscart, self.masspole
        half = self.pole_length / 2.0  # centre of mass of the rod
        inertia = mass_p * self.pole_length**2 / 3.0  # about the hinge
        sin_t, cos_t = math.sin(theta), math.cos(theta)
        # M(q) q_ddot = rhs with the centre of mass at (x - half sin(theta), -half cos(theta))
        m11, m12, m22 = mass_c + mass_p, -mass_p * half * cos_t, inertia
        rhs1 = force - self.damping_cart * x_dot - mass_p * half * sin_t * theta_dot**2
        rhs2 = -mass_p * self.gravity * half * sin_t - self.damping_pole * theta_dot
        det = m11 * m22 - m12 * m12
        x_acc = (m22 * rhs1 - m12 * rhs2) / det
        theta_acc = (m11 * rhs2 - m12 * rhs1) / det
        return np.array([x_dot, theta_dot, x_acc, theta_acc], dtype=np.float64)

    def _substep(self, state: np.ndarray, force: float) -> np.ndarray:
        h = self.sim_dt
        k1 = self._derivatives(state, force)
        k2 = self._derivatives(state + 0.5 * h * k1, force)
        k3 = self._derivatives(state + 0.5 * h * k2, force)
        k4 = self._derivatives(state + h * k3, force)
        state = state + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if abs(state[0]) > self.rail_limit:  # end of the rail: the cart stops there
            state[0] = math.copysign(self.rail_limit, state[0])
            if state[2] * state[0] > 0:
                state[2] = 0.0
        return state

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.state is not None, "Call reset() before step()."
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        force = self.gear * float(np.clip(u[0], -self.action_limit, self.action_limit))
        state = self.state
        for _ in range(self.frame_skip):
            state = self._substep(state, force)
        self.state = state
        length = self.pole_length
        x, theta = state[0], state[1]
        dist_sq = (x - length * math.sin(theta)) ** 2 + (length * math.cos(theta) + length) ** 2
        reward = math.exp(-dist_sq / length**2) - tasks.CARTPOLE_SWINGUP_ACTION_COST * float(np.sum(u**2))
        return self.state.astype(np.float32), reward, False, False, {}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        x, theta = self.state[0], self.state[1]
        return render_cartpole(float(x), math.pi - float(theta), self.pole_length, self.rail_limit)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.state = self.np_random.normal(0.0, self.init_noise_std, size=(4,)).astype(np.float64)
        return self.state.astype(np.float32), {}


def register_cartpole_envs() -> None:
    """Register ``sb3_mbrl/CartPoleContinuous-v0`` and ``sb3_mbrl/CartPoleSwingUp-v0`` (200 steps each); idempotent."""
    for env_id, entry_point in (
        (CARTPOLE_CONTINUOUS_ID, "sb3_mbrl.common.envs.cartpole:CartPoleContinuousEnv"),
        (CARTPOLE_SWINGUP_ID, "sb3_mbrl.common.envs.cartpole:CartPoleSwingUpEnv"),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=200)

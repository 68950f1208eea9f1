"""
Two small continuous-control envs written the way a new user writes one, for the MBPO defaults benchmark.

Neither is known to sb3-mbrl's task registry: MBPO learns their rewards, and the user passes the termination
function they would write (``point_reach_termination``: never; ``ball_beam_termination``: the ball left the beam).

- ``PointReach-v0``: a damped 2-D point mass driven to a random goal that is part of the observation
  (obs ``(px, py, vx, vy, gx, gy)``, action: force in ``[-1, 1]^2``, reward ``-|p - g| - 0.01 |a|^2``, 100 steps, no
  terminations). A PD controller scores about -8 to -10.
- ``BallBeam-v0``: a ball rolling on a beam whose tilt rate the agent sets (obs ``(x, x_dot, phi, phi_dot)``, action:
  tilt acceleration in ``[-1, 1]``, reward ``1 - x^2 - 0.1 phi^2`` per step alive; the episode terminates when the ball
  leaves the beam ``|x| > 1``; 200 steps). Nonlinear (``sin``), unstable without control; holding the ball near the
  centre for the whole episode scores close to 200.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces


class PointReachEnv(gym.Env):
    """Drive a damped 2-D point mass to a random goal (see the module docstring)."""

    dt, damping = 0.1, 0.5

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.state = np.zeros(6, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        pos = self.np_random.uniform(-1.0, 1.0, size=2)
        goal = self.np_random.uniform(-1.0, 1.0, size=2)
        self.state = np.concatenate([pos, np.zeros(2), goal]).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        pos, vel, goal = self.state[:2].astype(np.float64), self.state[2:4].astype(np.float64), self.state[4:]
        vel = vel + self.dt * (2.0 * a - self.damping * vel)
        pos = pos + self.dt * vel
        self.state = np.concatenate([pos, vel, goal]).astype(np.float32)
        reward = -float(np.linalg.norm(pos - goal)) - 0.01 * float(np.sum(a**2))
        return self.state.copy(), reward, False, False, {}


def point_reach_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """PointReach never terminates (only the 100-step time limit ends an episode)."""
    return th.zeros(next_obs.shape[:-1], dtype=th.bool, device=next_obs.device)


class BallBeamEnv(gym.Env):
    """Keep a ball on a beam by tilting it (see the module docstring)."""

    dt, gravity = 0.05, 9.81

    def __init__(self) -> None:
        high = np.array([1.5, np.inf, np.pi, np.inf], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state = np.zeros(4)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform([-0.5, -0.2, -0.1, 0.0], [0.5, 0.2, 0.1, 0.0])
        return self.state.astype(np.float32), {}

    def step(self, action):
        u = float(np.clip(np.asarray(action).reshape(-1)[0], -1.0, 1.0))
        x, x_dot, phi, phi_dot = self.state
        phi_dot = 0.9 * phi_dot + self.dt * 8.0 * u  # damped tilt rate, driven by the action
        phi = float(np.clip(phi + self.dt * phi_dot, -0.5, 0.5))
        x_acc = -(5.0 / 7.0) * self.gravity * np.sin(phi) - 0.1 * x_dot  # a rolling ball, a little friction
        x_dot = x_dot + self.dt * x_acc
        x = x + self.dt * x_dot
        self.state = np.array([x, x_dot, phi, phi_dot])
        terminated = bool(abs(x) > 1.0)
        reward = 0.0 if terminated else 1.0 - x**2 - 0.1 * phi**2
        return self.state.astype(np.float32), float(reward), terminated, False, {}


def ball_beam_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """BallBeam terminates when the ball has left the beam."""
    return next_obs[..., 0].abs() > 1.0


def register_custom_envs() -> None:
    """Register ``PointReach-v0`` and ``BallBeam-v0`` with Gymnasium (idempotent)."""
    for env_id, entry_point, steps in (
        ("PointReach-v0", PointReachEnv, 100),
        ("BallBeam-v0", BallBeamEnv, 200),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=steps)

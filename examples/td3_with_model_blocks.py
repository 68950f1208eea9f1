"""
The model-based blocks attached to an off-the-shelf SB3 algorithm (TD3) by hand: MBPO's recipe without MBPO.

Three pieces turn an off-policy agent into a Dyna-style model-based one:

1. ``replay_buffer_class=ModelAugmentedReplayBuffer``: a replay buffer that also holds imagined transitions and
   returns ``real_ratio`` real / the rest imagined in every ``sample()``, so TD3's ``train()`` is untouched;
2. ``td3.dynamics_model = EnsembleDynamicsModel(...)``: the callbacks find the model on this attribute;
3. ``callback=[ModelLearningCallback(...), ImaginationCallback(...)]``: fit the model on the real data every
   ``model_train_freq`` steps, then branch short imagined rollouts from real states with TD3's current actor
   (both run in ``on_rollout_end``, before each ``train()``; keep this order).

Pendulum never terminates, so the model needs no termination function. To save the hand-attached model with the
agent (as state dicts, as MBPO does), the TD3 class gets :class:`~sb3_mbrl.DynamicsModelSaveMixin` first in its bases;
a plain ``TD3.save()`` would cloudpickle the whole model into the zip's JSON data.

    python examples/td3_with_model_blocks.py           # about 2 minutes on one CPU core
    python examples/td3_with_model_blocks.py --quick   # a smoke run (also: SB3_MBRL_QUICK=1)
"""

import os
import sys

import gymnasium as gym
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mbrl import (
    DynamicsModelSaveMixin,
    EnsembleDynamicsModel,
    ImaginationCallback,
    ModelAugmentedReplayBuffer,
    ModelLearningCallback,
)

QUICK = "--quick" in sys.argv or os.environ.get("SB3_MBRL_QUICK") == "1"


class TD3WithModel(DynamicsModelSaveMixin, TD3):
    """TD3 whose save()/load() keep the hand-attached dynamics model (weights, normalisers, optimiser)."""


def random_return(env: gym.Env, n_episodes: int = 10) -> float:
    total = 0.0
    for episode in range(n_episodes):
        env.reset(seed=episode)
        env.action_space.seed(episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
    return total / n_episodes


def main() -> None:
    th.set_num_threads(1)
    n_timesteps, gradient_steps, hidden, model_epochs = (300, 1, (16,), 2) if QUICK else (4000, 5, (64, 64), 30)
    env = gym.make("Pendulum-v1")
    td3 = TD3WithModel(
        "MlpPolicy", env, learning_rate=1e-3, learning_starts=100 if QUICK else 500, gradient_steps=gradient_steps,
        policy_kwargs=dict(net_arch=[64, 64]), seed=0,
        # 1. the augmented buffer: 10% real, 90% imagined rows per batch
        replay_buffer_class=ModelAugmentedReplayBuffer, replay_buffer_kwargs=dict(real_ratio=0.1),
    )
    # 2. the dynamics model, where the callbacks look for it
    td3.dynamics_model = EnsembleDynamicsModel(
        td3.observation_space, td3.action_space, n_members=2 if QUICK else 5, n_elites=1 if QUICK else 3,
        hidden_sizes=hidden,
    )
    # 3. model fitting, then imagination (1-step rollouts, 50 per env step since the last fit)
    callbacks = [
        ModelLearningCallback(model_train_freq=250, fit_kwargs=dict(max_epochs=model_epochs), verbose=1),
        ImaginationCallback(rollouts_per_step=4 if QUICK else 50, rollout_schedule=(1, 1, 1, 1)),
    ]
    td3.learn(n_timesteps, callback=callbacks)

    mean_return, std_return = evaluate_policy(td3, gym.make("Pendulum-v1"), n_eval_episodes=10, warn=False)
    print(f"TD3 + model blocks after {n_timesteps} steps: return {mean_return:.1f} +/- {std_return:.1f} "
          f"(random actions: {random_return(gym.make('Pendulum-v1')):.1f})")
    print(f"model fits: {td3.model_based_state.n_fits}; imagined transitions in the pool: "
          f"{td3.replay_buffer.imagined_size}")
    # the model travels with the agent: load and continue
    td3.save("td3_with_model")
    loaded = TD3WithModel.load("td3_with_model", env=gym.make("Pendulum-v1"))
    print(f"loaded: dynamics model with {loaded.dynamics_model.n_members} members, "
          f"elites {loaded.dynamics_model.elite_idx.tolist()}")
    os.remove("td3_with_model.zip")


if __name__ == "__main__":
    main()

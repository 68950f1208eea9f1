# PETS (Chua et al. 2018, https://arxiv.org/abs/1805.12114) in rl-zoo3's hyperparameter format.
# Written against the planned PETS API (sb3_mbrl.PETS, policy "MPCPolicy"); `sb3-mbrl train --algo pets` becomes
# available when the class is merged. Rewards come from the known task functions (sb3_mbrl.common.tasks).
#
# The cart-pole swing-up and HalfCheetah entries follow the authors' configs (github.com/kchua/handful-of-trials,
# dmbrl/config/{cartpole,halfcheetah}.py and default.py): probabilistic ensemble of 5, TS-infinity propagation
# ("fixed") with 20 particles, CEM with 5 iterations, 10% elites and momentum 0.1 (population 400 for cart-pole,
# 500 for HalfCheetah), planning horizon 25 / 30, model layers 3x500 / 4x200, 5 model epochs after each
# episode, one random episode before the first fit, 50 / 300 episodes. Other entries are untuned starting points
# sized for a CPU (smaller populations, fewer particles). Results: pending.
#
# CartPole-v1 (Discrete actions) plans by Monte Carlo tree search through the learned ensemble (planner 'mcts',
# docs/algorithms/mcts.md): the known CartPole termination, the learned reward, a small ensemble fitted long on
# little data; tests/test_pets_mcts.py's learning check (300 steps) uses these settings.

Pendulum-v1:
  n_timesteps: 3000
  policy: 'MPCPolicy'
  model_kwargs: {n_members: 5, hidden_sizes: [200, 200]}
  model_fit_kwargs: {max_epochs: 25}
  planner: 'cem'
  planner_kwargs:
    population_size: 200
    iterations: 3
    elite_fraction: 0.1
    alpha: 0.1
  horizon: 15
  n_particles: 10
  propagation: 'fixed'
  learning_starts: 200
  model_train_freq: 200

InvertedPendulum-v5:
  n_timesteps: 5000
  policy: 'MPCPolicy'
  model_kwargs: {n_members: 5, hidden_sizes: [200, 200, 200]}
  model_fit_kwargs: {max_epochs: 25}
  planner: 'cem'
  planner_kwargs:
    population_size: 200
    iterations: 3
    elite_fraction: 0.1
    alpha: 0.1
  horizon: 15
  n_particles: 10
  propagation: 'fixed'
  learning_starts: 250
  model_train_freq: 250

sb3_mbrl/CartPoleSwingUp-v0:
  n_timesteps: 10000
  policy: 'MPCPolicy'
  model_kwargs: {n_members: 5, hidden_sizes: [500, 500, 500]}
  model_fit_kwargs: {max_epochs: 5}
  planner: 'cem'
  planner_kwargs:
    population_size: 400
    iterations: 5
    elite_fraction: 0.1
    alpha: 0.1
  horizon: 25
  n_particles: 20
  propagation: 'fixed'
  learning_starts: 200
  model_train_freq: 200

# Gymnasium's Reacher is the planar 2-link arm (50-step episodes), not the paper's 7-DoF Reacher3D.
Reacher-v5:
  n_timesteps: 5000
  policy: 'MPCPolicy'
  model_kwargs: {n_members: 5, hidden_sizes: [200, 200, 200]}
  model_fit_kwargs: {max_epochs: 5}
  planner: 'cem'
  planner_kwargs:
    population_size: 400
    iterations: 5
    elite_fraction: 0.1
    alpha: 0.1
  horizon: 25
  n_particles: 20
  propagation: 'fixed'
  learning_starts: 250
  model_train_freq: 250

HalfCheetah-v5:
  n_timesteps: !!float 300000
  policy: 'MPCPolicy'
  model_kwargs: {n_members: 5, hidden_sizes: [200, 200, 200, 200]}
  model_fit_kwargs: {max_epochs: 5}
  planner: 'cem'
  planner_kwargs:
    population_size: 500
    iterations: 5
    elite_fraction: 0.1
    alpha: 0.1
  horizon: 30
  n_particles: 20
  propagation: 'fixed'
  learning_starts: 1000
  model_train_freq: 1000

CartPole-v1:
  n_timesteps: 1000
  policy: 'MPCPolicy'
  model_kwargs: {n_members: 3, n_elites: 3, hidden_sizes: [32, 32]}
  model_fit_kwargs: {max_epochs: 50, patience: 50}
  planner: 'mcts'
  planner_kwargs:
    n_simulations: 16
    rollout_depth: 10
    n_rollouts: 4
  learning_starts: 100
  model_train_freq: 50

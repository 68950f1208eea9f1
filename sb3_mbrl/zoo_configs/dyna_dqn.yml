# DynaDQN (DQN trained on real and model-imagined transitions, MBPO-style branched rollouts) in rl-zoo3's format.
# The DQN part is rl-zoo3's tuned DQN entry for each task (rl_zoo3/hyperparams/dqn.yml), so that the curves compare
# with `sb3-mbrl train --algo dqn`, with two changes: 256 updates per 256 env steps (the zoo's 128 on CartPole plus
# as many planning updates) and the zoo's learning rate annealed linearly to 0 (`lin_`: with a constant rate solved
# CartPole runs fall back). The model part is DynaDQN's defaults; both entries are benchmarked
# (benchmarks/dyna_dqn_cartpole.py, results in benchmarks/README.md).

CartPole-v1:
  # DynaDQN's class defaults: the zoo's DQN but 256 updates per 256 steps and the rate annealed, half of each batch
  # imagined, 5-step rollouts with 5-step imagined returns; 5 seeds: solved at a median of 19k steps, 4 of 5 end
  # solved at 50k (results/dyna_dqn_cartpole_lin_lr.json)
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_rate: lin_2.3e-3
  batch_size: 64
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  target_update_interval: 10
  train_freq: 256
  gradient_steps: 256
  exploration_fraction: 0.16
  exploration_final_eps: 0.04
  policy_kwargs: "dict(net_arch=[256, 256])"
  model_kwargs: {n_members: 5, n_elites: 3, hidden_sizes: [64, 64]}
  model_fit_kwargs: {max_steps: 1000}
  model_train_freq: 1000
  rollouts_per_step: 20
  rollout_schedule: [0, 1, 5, 5]
  imagined_n_steps: 5
  real_ratio: 0.5

Acrobot-v1:
  # the zoo's Acrobot DQN with DynaDQN's updates and model defaults (Acrobot's termination is known); 5 seeds:
  # solved (3 evaluations >= -100) at a median of 26k steps (results/dyna_dqn_acrobot_lin_lr.json)
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: lin_6.3e-4
  batch_size: 128
  buffer_size: 50000
  learning_starts: 0
  gamma: 0.99
  target_update_interval: 250
  train_freq: 256
  gradient_steps: 256
  exploration_fraction: 0.12
  exploration_final_eps: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  model_kwargs: {n_members: 5, n_elites: 3, hidden_sizes: [64, 64]}
  model_fit_kwargs: {max_steps: 1000}
  model_train_freq: 1000
  rollouts_per_step: 20
  rollout_schedule: [0, 1, 5, 5]
  imagined_n_steps: 5
  real_ratio: 0.5

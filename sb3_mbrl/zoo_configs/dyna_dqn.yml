# DynaDQN (DQN trained on real and model-imagined transitions, MBPO-style branched rollouts) in rl-zoo3's format.
# Written against the planned DynaDQN API (sb3_mbrl.DynaDQN); `sb3-mbrl train --algo dyna_dqn` becomes available
# when the class is merged. The DQN part is rl-zoo3's tuned DQN entry for each task (rl_zoo3/hyperparams/dqn.yml)
# so that the curves compare with `sb3-mbrl train --algo dqn`; the model part is an untuned starting point.
# Results: pending.

CartPole-v1:
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_rate: !!float 2.3e-3
  batch_size: 64
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  target_update_interval: 10
  train_freq: 256
  gradient_steps: 128
  exploration_fraction: 0.16
  exploration_final_eps: 0.04
  policy_kwargs: "dict(net_arch=[256, 256])"
  ensemble_size: 5
  n_elites: 3
  model_hidden_sizes: [200, 200]
  model_train_freq: 256
  model_max_epochs: 10
  rollouts_per_step: 20
  rollout_schedule: [0, 1, 1, 1]
  real_ratio: 0.5

Acrobot-v1:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 6.3e-4
  batch_size: 128
  buffer_size: 50000
  learning_starts: 0
  gamma: 0.99
  target_update_interval: 250
  train_freq: 4
  gradient_steps: -1
  exploration_fraction: 0.12
  exploration_final_eps: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  ensemble_size: 5
  n_elites: 3
  model_hidden_sizes: [200, 200]
  model_train_freq: 250
  model_max_epochs: 10
  rollouts_per_step: 20
  rollout_schedule: [0, 1, 1, 1]
  real_ratio: 0.5

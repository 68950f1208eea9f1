# MBPO (Janner et al. 2019, https://arxiv.org/abs/1906.08253) in rl-zoo3's hyperparameter format.
# `sb3-mbrl train --algo mbpo --env <id>` reads this file; with rl-zoo3 directly: `-conf zoo_configs/mbpo.yml`.
# The sb3_mbrl/zoo_configs/ copy ships in the package; zoo_configs/ at the top of the repo must stay identical
# (tests/test_zoo.py checks it).
#
# MuJoCo entries follow the authors' released configs (github.com/jannerm/mbpo: examples/config/<task>/0.py,
# examples/development/base.py): epochs of 1000 env steps (250 for InvertedPendulum), model refit every 250 steps,
# 400 branched rollouts per env step (rollout_batch_size 100e3 / 250), ensemble of 7 with 5 elites, real_ratio
# 0.05, model pool kept for 1 epoch, 4x200 model layers, SAC with 2x256 networks, lr 3e-4, tau 5e-3, 5000
# initial random steps, per-task SAC updates per env step (n_train_repeat), target entropy and rollout schedule
# [epoch_min, epoch_max, k_min, k_max]. n_timesteps are the lengths of the paper's learning curves.
# Note: the released configs use epoch_max 150 for Hopper, Walker2d and HalfCheetah (Hopper [20, 150, 1, 15]);
# other write-ups quote [20, 100, 1, 15] for Hopper. We follow the released files.
# MuJoCo results: pending (benchmarks/ will hold the runs and how to replicate them).

# Embedded default (`sb3-mbrl train` with no arguments), small enough for a laptop CPU with one torch thread:
# small nets, a constant rollout length of 1, 5 SAC updates per env step, 4000 env steps (rl-zoo3's SAC entry trains
# for 20000 steps on this task). Measured (2 seeds, one torch thread): final deterministic evaluation return -125
# and -140 (about -150 to -250 from 2200-2400 steps on), about 3 minutes of CPU time; details in
# docs/algorithms/mbpo.md ("Results").
Pendulum-v1:
  n_timesteps: 4000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  learning_starts: 250
  batch_size: 256
  gradient_steps: 5
  policy_kwargs: "dict(net_arch=[64, 64])"
  model_kwargs: {n_members: 5, n_elites: 3, hidden_sizes: [64, 64], probabilistic: True}
  model_fit_kwargs: {max_epochs: 30, min_steps: 0}
  model_train_freq: 250
  rollouts_per_step: 50
  rollout_schedule: [1, 1, 1, 1]
  epoch_length: 1000
  real_ratio: 0.1

# InvertedPendulum: examples/config/inverted_pendulum/0.py (80 epochs of 250 steps = 20k steps, 10 updates per
# step, k = 1 throughout, target entropy -0.05, 500 initial steps).
InvertedPendulum-v5:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_starts: 500
  gradient_steps: 10
  target_entropy: -0.05
  policy_kwargs: "dict(net_arch=[256, 256])"
  model_kwargs: {n_members: 7, n_elites: 5, hidden_sizes: [200, 200, 200, 200], probabilistic: True}
  model_fit_kwargs: {min_steps: 0}
  model_train_freq: 250
  rollouts_per_step: 400
  rollout_schedule: [1, 15, 1, 1]
  epoch_length: 250
  model_retain_epochs: 1
  real_ratio: 0.05

Hopper-v5: &mujoco-defaults
  n_timesteps: !!float 125000
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  buffer_size: 1000000
  learning_starts: 5000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  gradient_steps: 20
  target_entropy: -1
  policy_kwargs: "dict(net_arch=[256, 256])"
  model_kwargs: {n_members: 7, n_elites: 5, hidden_sizes: [200, 200, 200, 200], probabilistic: True}
  model_fit_kwargs: {min_steps: 0}
  model_train_freq: 250
  rollouts_per_step: 400
  rollout_schedule: [20, 150, 1, 15]
  epoch_length: 1000
  model_retain_epochs: 1
  real_ratio: 0.05

Walker2d-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 300000
  target_entropy: -3
  rollout_schedule: [20, 150, 1, 1]

HalfCheetah-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 400000
  gradient_steps: 40
  target_entropy: -3
  rollout_schedule: [20, 150, 1, 1]

# The paper's Ant drops the contact forces from the observation (AntTruncatedObs, 27 dims); Ant-v5 does the same
# with include_cfrc_ext_in_observation=False. rl-zoo3 does not pass a YAML's env_kwargs to its evaluation env:
# `sb3-mbrl train` adds them as --eval-env-kwargs; with rl-zoo3 directly, pass
# `--eval-env-kwargs include_cfrc_ext_in_observation:False`.
Ant-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 300000
  env_kwargs:
    include_cfrc_ext_in_observation: False
  target_entropy: -4
  rollout_schedule: [20, 100, 1, 25]

# === gymnasium-robotics (goal-conditioned, Dict observations flattened for the dynamics model) ===
# `--gym-packages gymnasium_robotics` is optional: sb3-mbrl imports it when the env id is unknown.
# Untuned: these entries run end to end; no result yet.

PointMaze_UMazeDense-v3:
  n_timesteps: !!float 30000
  policy: 'MlpPolicy'
  env_wrapper: gymnasium.wrappers.FlattenObservation
  monitor_kwargs: "dict(info_keywords=('success',))"
  learning_rate: !!float 1e-3
  learning_starts: 1000
  gradient_steps: 10
  policy_kwargs: "dict(net_arch=[256, 256])"
  model_kwargs: {n_members: 5, n_elites: 3, hidden_sizes: [200, 200, 200]}
  model_train_freq: 250
  rollouts_per_step: 100
  rollout_schedule: [1, 1, 1, 1]
  real_ratio: 0.1
  # the maze never terminates (continuing_task=True by default): no learned termination head
  learn_termination: False

# FetchReach: with gymnasium-robotics 1.4.2 and mujoco 4.0.1 the Fetch envs fail to build (an assertion on joint
# types in gymnasium_robotics.utils.mujoco_utils.set_joint_qpos); the entry is kept for versions where they build.
FetchReachDense-v4:
  n_timesteps: !!float 20000
  policy: 'MlpPolicy'
  env_wrapper: gymnasium.wrappers.FlattenObservation
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  gamma: 0.95
  learning_rate: !!float 1e-3
  learning_starts: 1000
  gradient_steps: 10
  policy_kwargs: "dict(net_arch=[64, 64])"
  model_kwargs: {n_members: 5, n_elites: 3, hidden_sizes: [200, 200, 200]}
  model_train_freq: 250
  rollouts_per_step: 100
  rollout_schedule: [1, 1, 1, 1]
  real_ratio: 0.1
  learn_termination: False

# Goal envs natively (Dict observations, no FlattenObservation): MultiInputPolicy on a goal env makes MBPO combine
# HER with imagined goal rollouts (docs/algorithms/mbpo.md, "Goal-conditioned tasks"). `replay_buffer_class:
# HerReplayBuffer` (MBPO's goal buffer subclasses it) as in rl-zoo3's her.yml: rl-zoo3's enjoy then loads the agent
# with its env, which a HER buffer needs; replay_buffer_kwargs are HerReplayBuffer's.
#
# FetchReach: the settings of benchmarks/mbpo_her_fetch.py (success rate 0.95 reached at 1,500 / 2,500 / 2,500 env
# steps on seeds 0 / 1 / 2, the zoo's SAC + HER at 5,500; docs/algorithms/mbpo.md); the model is MBPO's default
# ensemble (7 x 4x200, 5 elites, deterministic), written out; 3,000 steps as the benchmark.
FetchReach-v4:
  n_timesteps: 3000
  policy: 'MultiInputPolicy'
  replay_buffer_class: HerReplayBuffer
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  gamma: 0.95
  learning_rate: !!float 1e-3
  learning_starts: 500
  batch_size: 256
  gradient_steps: 5
  buffer_size: 100000
  model_kwargs: {n_members: 7, n_elites: 5, hidden_sizes: [200, 200, 200, 200]}
  model_train_freq: 250
  rollouts_per_step: 100
  rollout_schedule: [1, 1, 1, 1]
  real_ratio: 0.5
  replay_buffer_kwargs: {n_sampled_goal: 4, goal_selection_strategy: future}

# FetchPush: NOT benchmarked, a starting point only. rl-zoo3's her.yml agent settings for FetchPush (gamma 0.95,
# lr 1e-3, tau 0.05, batch 2048, 3 x 512 networks, one update per env step, HER with 4 "future" goals; its
# TimeFeatureWrapper left out, since the model would have to predict the time feature) with the FetchReach entry's
# model and imagination. Issue 20's FetchPush comparison at 50,000 steps was not run: one update of these networks
# costs 0.64 CPU-s on one core here (the zoo's TQC baseline alone would take about 9 CPU-hours per seed).
FetchPush-v4:
  n_timesteps: !!float 1e6
  policy: 'MultiInputPolicy'
  replay_buffer_class: HerReplayBuffer
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  gamma: 0.95
  learning_rate: !!float 1e-3
  tau: 0.05
  learning_starts: 1000
  batch_size: 2048
  gradient_steps: 1
  buffer_size: 1000000
  policy_kwargs: "dict(net_arch=[512, 512, 512])"
  model_kwargs: {n_members: 7, n_elites: 5, hidden_sizes: [200, 200, 200, 200]}
  model_train_freq: 250
  rollouts_per_step: 100
  rollout_schedule: [1, 1, 1, 1]
  real_ratio: 0.5
  replay_buffer_kwargs: {n_sampled_goal: 4, goal_selection_strategy: future}

# sb3-mbrl's cheap sparse-reward goal task (sb3_mbrl.common.envs.GoalPointReachEnv), with the settings of
# tests/test_mbpo_her.py's learning check: its reachable variant (20 steps of 0.2, success within 0.15; reached
# goals in >= 50 % of the episodes after 1,000 env steps, a random policy in <= 10 %).
GoalPointReach-v0:
  n_timesteps: 1000
  policy: 'MultiInputPolicy'
  replay_buffer_class: HerReplayBuffer
  env_kwargs:
    max_episode_steps: 20
    step_size: 0.2
    distance_threshold: 0.15
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  gamma: 0.95
  learning_rate: !!float 1e-3
  learning_starts: 200
  batch_size: 128
  gradient_steps: 2
  buffer_size: 10000
  policy_kwargs: "dict(net_arch=[64, 64])"
  model_kwargs: {n_members: 3, n_elites: 2, hidden_sizes: [64, 64]}
  model_fit_kwargs: {min_steps: 100, max_epochs: 20}
  model_train_freq: 200
  rollouts_per_step: 20
  real_ratio: 0.5

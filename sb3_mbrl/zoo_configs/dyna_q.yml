# Tabular Dyna-Q / Dyna-Q+ / prioritized sweeping (Sutton & Barto 2018, sections 8.2-8.4) in rl-zoo3's format.
# Written against the planned DynaQ API (sb3_mbrl.DynaQ, policy "TabularQPolicy"); `sb3-mbrl train --algo dyna_q`
# becomes available when the class is merged. The book's epsilon is fixed: exploration_initial_eps equals
# exploration_final_eps.
#
# The mazes have no time limit (as in the book); a greedy policy in an evaluation episode can walk into a wall
# forever, so the entries pass max_episode_steps to gymnasium.make (env_kwargs; rl-zoo3 does not pass a YAML's
# env_kwargs to its evaluation env: `sb3-mbrl train` adds them as --eval-env-kwargs, with rl-zoo3 directly pass
# `--eval-env-kwargs max_episode_steps:2000`; an env_wrapper TimeLimit would sit outside rl-zoo3's Monitor, whose
# evaluation would then never count a truncated episode). The blocking and shortcut mazes change after
# `change_step` steps of *their own* env: rl-zoo3's evaluation env changes on its own clock, so read the training
# curve (monitor.csv, cumulative reward as in the book's Figures 8.4 and 8.5) for those two. Results: pending.

# Example 8.1 (Figure 8.2): alpha 0.1, gamma 0.95, epsilon 0.1, n = 50 planning steps.
sb3_mbrl/DynaMaze-v0:
  n_timesteps: 3000
  policy: 'TabularQPolicy'
  env_kwargs:
    max_episode_steps: 2000
  learning_rate: 0.1
  gamma: 0.95
  exploration_initial_eps: 0.1
  exploration_final_eps: 0.1
  n_planning_steps: 50
  planning_mode: 'uniform'
  model_type: 'deterministic'

# Example 8.2 (Figure 8.4): the short path is blocked after 1000 steps; 3000 steps in all. Dyna-Q+ bonus kappa.
sb3_mbrl/BlockingMaze-v0:
  n_timesteps: 3000
  policy: 'TabularQPolicy'
  env_kwargs:
    max_episode_steps: 2000
  learning_rate: 1.0
  gamma: 0.95
  exploration_initial_eps: 0.1
  exploration_final_eps: 0.1
  n_planning_steps: 10
  planning_mode: 'uniform'
  kappa: !!float 1e-4
  model_type: 'deterministic'

# Example 8.3 (Figure 8.5): a shorter path opens after 3000 steps; 6000 steps in all.
sb3_mbrl/ShortcutMaze-v0:
  n_timesteps: 6000
  policy: 'TabularQPolicy'
  env_kwargs:
    max_episode_steps: 2000
  learning_rate: 1.0
  gamma: 0.95
  exploration_initial_eps: 0.1
  exploration_final_eps: 0.1
  n_planning_steps: 10
  planning_mode: 'uniform'
  kappa: !!float 1e-3
  model_type: 'deterministic'

# Slippery FrozenLake is stochastic: the model keeps transition counts.
FrozenLake-v1:
  n_timesteps: 20000
  policy: 'TabularQPolicy'
  learning_rate: 0.1
  gamma: 0.99
  exploration_initial_eps: 0.1
  exploration_final_eps: 0.1
  n_planning_steps: 10
  planning_mode: 'uniform'
  model_type: 'stochastic'

# Example 6.6's step size 0.5 and epsilon 0.1 (there for Sarsa and Q-learning).
CliffWalking-v1:
  n_timesteps: 10000
  policy: 'TabularQPolicy'
  learning_rate: 0.5
  gamma: 0.99
  exploration_initial_eps: 0.1
  exploration_final_eps: 0.1
  n_planning_steps: 10
  planning_mode: 'uniform'
  model_type: 'deterministic'

Taxi-v4:
  n_timesteps: 50000
  policy: 'TabularQPolicy'
  learning_rate: 0.5
  gamma: 0.99
  exploration_initial_eps: 0.1
  exploration_final_eps: 0.1
  n_planning_steps: 20
  planning_mode: 'prioritized'
  theta: !!float 1e-4
  model_type: 'deterministic'

# Dreamer (DreamerV3 from state vectors) in rl-zoo3's format: the settings of benchmarks/dreamer_states.py, sized for
# one CPU thread (small updates often: 8 sequences of 16 steps every 4 env steps). Results: docs/algorithms/dreamer.md.

Pendulum-v1:
  n_timesteps: 20000
  policy: 'DreamerPolicy'
  gamma: 0.99
  learning_starts: 1000
  batch_size: 8
  sequence_length: 16
  train_freq: 4

CartPole-v1:
  n_timesteps: !!float 5e4
  policy: 'DreamerPolicy'
  gamma: 0.99
  learning_starts: 1000
  batch_size: 8
  sequence_length: 16
  train_freq: 4

# Dreamer (DreamerV3 from state vectors and from frames) in rl-zoo3's format: the settings of
# benchmarks/dreamer_states.py, sized for one CPU thread (small updates often: 8 sequences of 16 steps every 4 env
# steps). Results: docs/algorithms/dreamer.md.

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
  # the cart leaves the track unseen without these (benchmarks/README.md, "Why Dreamer's CartPole curve falls")
  cont_pos_weight: 10
  policy_kwargs: "dict(normalize_observations=True)"

# every env step a training round (a train ratio of 128 instead of 32) and both options: without either, 20,000
# steps did not learn it (benchmarks/README.md, "Dreamer on InvertedPendulum-v5")
InvertedPendulum-v5:
  n_timesteps: 10000
  policy: 'DreamerPolicy'
  gamma: 0.99
  learning_starts: 1000
  batch_size: 8
  sequence_length: 16
  train_freq: 1
  cont_pos_weight: 10
  policy_kwargs: "dict(normalize_observations=True)"

# from 64 x 64 RGB frames (sb3_mbrl.common.envs.make_pixel_env; needs the `pixels` extra): the CNN encoder and
# decoder (policy_kwargs cnn_depth, 16 by default), the rest as from states; benchmarks/dreamer_pixels.py
sb3_mbrl/PendulumPixels-v1:
  n_timesteps: 20000
  policy: 'DreamerPolicy'
  gamma: 0.99
  learning_starts: 1000
  batch_size: 8
  sequence_length: 16
  train_freq: 4
  buffer_size: 100000

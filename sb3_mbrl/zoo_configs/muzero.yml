# MuZero (first version: PUCT search over a learned latent model, Discrete actions, flat Box observations) in
# rl-zoo3's format. The visit-count temperature is a constant here (a YAML file cannot name a schedule); without
# `temperature` the class default, visit_temperature (1, 0.5, 0.25 over the run), applies.

# The settings of tests/test_muzero.py's learning check and benchmarks/muzero_sparse.py (opened the lock by 900 env
# steps on 5 of 5 seeds and kept it open; results: docs/algorithms/muzero.md); 3,000 steps as the benchmark.
sb3_mbrl/CombinationLock-v0:
  n_timesteps: 3000
  policy: 'MuZeroPolicy'
  gamma: 0.9
  n_simulations: 25
  td_steps: 15
  temperature: 1.0
  batch_size: 64
  gradient_steps: 2
  learning_rate: !!float 1e-2
  learning_starts: 100
  policy_kwargs: "dict(net_arch=[32], latent_dim=16)"

# The class defaults (25 simulations, 5 unroll steps, 10-step targets, batch 128): benchmarks/muzero_cartpole.py
# (3 seeds, 10 deterministic episodes every 2,500 steps; docs/algorithms/muzero.md) for the 30,000 env steps of
# issue 17's CartPole target (mean >= 475).
CartPole-v1:
  n_timesteps: !!float 3e4
  policy: 'MuZeroPolicy'

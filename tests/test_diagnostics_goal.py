"""DiagnosticsCallback on a goal env (MBPO + HER, Dict observations): keys, the goal model's reward, reproducibility."""

from __future__ import annotations

import numpy as np
import torch as th
from test_diagnostics import POOL_KEYS, VALUE_KEYS, assert_finite_keys, capture_logger, diagnostic_dumps

from sb3_mbrl import MBPO, DiagnosticsCallback
from sb3_mbrl.common.diagnostics import isolated_rng
from sb3_mbrl.common.goal import GoalModelAugmentedReplayBuffer, goal_model_state
from sb3_mbrl.common.trajectories import collect_trajectories

MODEL_KEYS = ["model_one_step_error", "model_k_step_error", "model_reward_error", "model_reward_pred_mean",
              "model_reward_real_mean", "model_disagreement"]


def tiny_goal_mbpo(seed: int = 0) -> MBPO:
    return MBPO(
        "MultiInputPolicy", "GoalPointReach-v0", learning_starts=100, gradient_steps=1, batch_size=32,
        policy_kwargs=dict(net_arch=[16]), model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)),
        model_fit_kwargs=dict(max_epochs=2), model_train_freq=100, rollouts_per_step=4, epoch_length=100,
        buffer_size=2000, seed=seed, device="cpu",
    )


def test_goal_env_keys_in_logger():
    agent = tiny_goal_mbpo()
    assert isinstance(agent.replay_buffer, GoalModelAugmentedReplayBuffer)
    writer = capture_logger(agent)
    callback = DiagnosticsCallback(diagnostics_freq=150, max_episode_steps=40, n_episodes=2, batch_size=64)
    agent.learn(330, callback=callback)
    dumps = diagnostic_dumps(writer)
    assert [d["diagnostics/timesteps"] for d in dumps] == [150, 300]
    last = dumps[-1]
    assert_finite_keys(last, [*VALUE_KEYS, "mc_return_soft", "overestimation_soft", *MODEL_KEYS, *POOL_KEYS, "ent_coef",
                              "entropy", "critic_loss_real", "critic_loss_imagined", "episode_length"])
    assert last["diagnostics/model_nan"] == 0
    assert last["diagnostics/episode_length"] == 30  # the env's own 30-step limit ends the episodes first
    assert last["diagnostics/q_estimate_min"] <= last["diagnostics/q_estimate"]
    # sparse rewards: 0 at the goal, else -1
    for key in ("model_reward_pred_mean", "model_reward_real_mean", "mc_return"):
        assert last[f"diagnostics/{key}"] <= 0, key
    assert 0 <= last["diagnostics/model_reward_error"] <= 1

    # the model's reward is the env's compute_reward of the predicted achieved goal (the goal model learns no reward:
    # its own reward head is a placeholder of zeros), on the same episodes (the run reseeds the env and the RNGs)
    env = callback.diagnostics_env
    with isolated_rng(callback.seed), th.no_grad():
        env.seed(callback.seed)
        trajectories = collect_trajectories(agent, env, 2, 40, deterministic=False, state_fn=goal_model_state)
    metrics = callback.run_diagnostics()
    model, buffer = agent.dynamics_model, agent.replay_buffer
    assert all(t.states.shape[1] == model.obs_dim == 4 for t in trajectories)
    assert all(set(t.observations) == {"observation", "achieved_goal", "desired_goal"} for t in trajectories)
    states = np.concatenate([t.states[:-1] for t in trajectories])
    actions = np.concatenate([t.actions for t in trajectories])
    desired = np.concatenate([t.observations["desired_goal"][:-1] for t in trajectories])
    next_states = model.sample(states, actions, propagation="mean").next_obs.cpu().numpy()
    expected = buffer.compute_reward(next_states[:, 2:], desired)
    assert metrics["model_reward_pred_mean"] == np.float64(expected).mean()
    real = np.concatenate([t.rewards for t in trajectories])
    assert metrics["model_reward_error"] == np.abs(expected.astype(np.float64) - real).mean()


def test_collect_trajectories_with_dict_observations():
    agent = tiny_goal_mbpo()
    trajectories = collect_trajectories(agent, agent.get_env(), 2, max_steps=12, state_fn=goal_model_state)
    for traj in trajectories:
        assert traj.actions.shape == (12, 2) and traj.rewards.shape == (12,)
        assert {key: value.shape for key, value in traj.observations.items()} == {
            "observation": (13, 2), "achieved_goal": (13, 2), "desired_goal": (13, 2)}
        np.testing.assert_array_equal(traj.states, goal_model_state(traj.observations))
        assert (traj.observations["desired_goal"] == traj.observations["desired_goal"][0]).all()
    # without a state_fn: the Dict's values, concatenated
    flat = collect_trajectories(agent, agent.get_env(), 1, max_steps=3)[0]
    assert flat.states.shape == (4, 6)


def test_same_goal_training_with_and_without_diagnostics():
    finals = []
    for with_callback in (False, True):
        agent = tiny_goal_mbpo(seed=1)
        callback = DiagnosticsCallback(diagnostics_freq=120, n_episodes=1, max_episode_steps=30) if with_callback else None
        agent.learn(260, callback=callback)
        if with_callback:
            assert callback.last_metrics["timesteps"] == 240
        finals.append([p.detach().clone() for p in agent.policy.parameters()] + [agent.replay_buffer.rewards.copy()])
    for a, b in zip(*finals, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

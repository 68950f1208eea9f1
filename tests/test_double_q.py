import gymnasium as gym
import torch as th
from stable_baselines3 import DQN
from torch import nn

from sb3_mbrl import DynaDQN
from sb3_mbrl.common.double_q import DoubleQTarget, attach_double_q
from tests.test_dyna_dqn import tiny


class Fixed(nn.Module):
    """A 'network' that returns fixed Q-values whatever the observation (one learnable offset)."""

    def __init__(self, values):
        super().__init__()
        self.values = th.tensor(values, dtype=th.float32)
        self.offset = nn.Parameter(th.zeros(()))

    def forward(self, obs):
        return self.values.expand(obs.shape[0], -1) + self.offset


def test_double_q_target_values_the_online_argmax_with_the_target_net():
    online, target = Fixed([0.0, 5.0, 1.0]), Fixed([3.0, 1.0, 7.0])
    double = DoubleQTarget(online, target)
    out = double(th.zeros(4, 2))
    assert out.shape == (4, 3)
    # DQN's train() takes the max over actions: the target net's value of the online net's argmax (action 1)
    assert th.equal(out.max(dim=1).values, th.full((4,), 1.0))
    assert target(th.zeros(4, 2)).max(dim=1).values[0] == 7.0  # what plain DQN would bootstrap with
    # only the target's parameters: SB3's Polyak update of q_net_target.parameters() is unchanged
    assert [p is q for p, q in zip(double.parameters(), target.parameters(), strict=True)] == [True]
    assert double.online is online


def test_dyna_dqn_double_q_trains_saves_and_loads(tmp_path):
    agent = tiny(double_q=True, target_update_interval=50)
    assert isinstance(agent.q_net_target, DoubleQTarget)
    assert agent.q_net_target.target is agent.policy.q_net_target and agent.q_net_target.online is agent.q_net
    calls = []
    agent.q_net_target.register_forward_hook(lambda module, args, out: calls.append(out.shape[0]))
    agent.learn(400)
    assert agent._n_updates > 0 and len(calls) == agent._n_updates  # every gradient step bootstrapped through it
    # the hard target update (tau = 1) still copies the online weights into the target network
    agent.target_update_interval = 1
    agent._on_step()
    for p, q in zip(agent.q_net.parameters(), agent.policy.q_net_target.parameters(), strict=True):
        assert th.equal(p, q)
    agent.save(tmp_path / "agent.zip")
    loaded = DynaDQN.load(tmp_path / "agent.zip", env=gym.make("CartPole-v1"), device="cpu")
    assert loaded.double_q and isinstance(loaded.q_net_target, DoubleQTarget)
    assert loaded.q_net_target.target is loaded.policy.q_net_target
    loaded.learn(200, reset_num_timesteps=False)
    assert not isinstance(tiny().q_net_target, DoubleQTarget)  # off by default


def test_attach_double_q_to_sb3_dqn():
    agent = DQN("MlpPolicy", "CartPole-v1", learning_starts=50, train_freq=25, gradient_steps=5,
                policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu")
    attach_double_q(agent)
    calls = []
    agent.q_net_target.register_forward_hook(lambda module, args, out: calls.append(1))
    agent.learn(200)
    assert len(calls) == agent._n_updates > 0

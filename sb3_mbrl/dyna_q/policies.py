"""Policies for tabular Dyna."""

from typing import Any, cast

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs


class TabularQPolicy(BasePolicy):
    """
    Greedy policy over a table of action values Q(s, a), for Discrete observation and action spaces.

    The table is the float64 torch buffer ``q_table`` of shape (n_states, n_actions): it lives in the policy's
    ``state_dict``, so SB3's ``save()``/``load()`` keep it. It always stays on the CPU, where the algorithm updates
    it in place through a NumPy view.

    :param observation_space: Observation space (Discrete)
    :param action_space: Action space (Discrete)
    :param initial_q_value: Value of every entry of the table when it is created
        (0 in Sutton & Barto; an optimistic value drives exploration)
    """

    q_table: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        initial_q_value: float = 0.0,
    ):
        for name, space in (("observation", observation_space), ("action", action_space)):
            if not isinstance(space, spaces.Discrete) or int(space.start) != 0:
                raise ValueError(f"TabularQPolicy needs a Discrete {name} space starting at 0, got {space}")
        super().__init__(observation_space, action_space)
        self.initial_q_value = initial_q_value
        n_states = int(cast(spaces.Discrete, observation_space).n)  # both checked above
        n_actions = int(cast(spaces.Discrete, action_space).n)
        self.register_buffer("q_table", th.full((n_states, n_actions), float(initial_q_value), dtype=th.float64))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(initial_q_value=self.initial_q_value)
        # BasePolicy's constructor does not take this one
        data.pop("normalize_images", None)
        return data

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """
        Greedy action(s) for a batch of states.

        :param observation: Batch of state indices
        :param deterministic: Whether ties between maximal actions go to the lowest action index (``True``)
            or are broken at random with torch's generator (``False``, as in the algorithm's training policy)
        :return: Batch of actions
        """
        q_values = self.q_table[cast(th.Tensor, observation).long().reshape(-1)]  # Discrete observations: no dict
        if deterministic:
            return q_values.argmax(dim=1)
        is_max = q_values == q_values.max(dim=1, keepdim=True).values
        scores = th.where(is_max, th.rand(q_values.shape, device=q_values.device), -1.0)
        return scores.argmax(dim=1)

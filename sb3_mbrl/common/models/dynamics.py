"""
Probabilistic ensemble dynamics model (PETS, MBPO) over SB3 observation and action spaces.

The model predicts the state difference ``next_obs - obs`` and, optionally, the reward (a Gaussian head, a mixture
of Gaussians or a deterministic MSE head) and a termination logit (a classifier). Inputs and targets are normalised with
statistics fitted from data and stored as buffers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device
from torch import nn
from torch.nn import functional as F

from sb3_mbrl.common.models.ensemble import EnsembleMLP
from sb3_mbrl.common.models.normalizer import Normalizer
from sb3_mbrl.common.models.trainer import fit_dynamics_model
from sb3_mbrl.common.tasks import RewardFn, TerminationFn, check_fn_output
from sb3_mbrl.common.utils import check_model_based_spaces, fused_adam_supported

# how EnsembleDynamicsModel.sample() picks the ensemble member of each row (the one list of them: the trajectory
# evaluation of the planners and PETS's policy check their propagation against it too)
PROPAGATIONS = ("random", "fixed", "mean")

_LOG_2PI = math.log(2.0 * math.pi)


class ModelPredictionError(FloatingPointError):
    """The dynamics model produced NaN or inf (its fit probably diverged)."""


class ModelSample(NamedTuple):
    """One imagined step for a batch of rows."""

    next_obs: th.Tensor  # (batch, obs_dim)
    reward: th.Tensor  # (batch,)
    terminated: th.Tensor  # (batch,) bool
    disagreement: th.Tensor | None  # (batch,) or None


def make_adam(params: Any, learning_rate: float, device: th.device) -> th.optim.Adam:
    """
    Adam with torch's fused kernel where the device supports it (CPU and CUDA in torch >= 2.4: one kernel for all
    parameters), else the default. The state dict is the same either way. At 7 x 4x200 on one CPU thread the gain
    per model train step was within noise in a quiet run (``benchmarks/model_throughput.py``).

    :param params: parameters or parameter groups (dicts with their own ``weight_decay``)
    :param learning_rate: learning rate
    :param device: the parameters' device
    """
    if fused_adam_supported(device):
        return th.optim.Adam(params, lr=learning_rate, fused=True)
    return th.optim.Adam(params, lr=learning_rate)


def window_frame_dim(obs_dim: int, act_dim: int, history_length: int, with_actions: bool) -> int | None:
    """
    Size of one frame of a :class:`~sb3_mbrl.common.envs.HistoryObservation` window of ``obs_dim`` numbers:
    ``history_length`` frames, then (``with_actions``) ``history_length - 1`` actions of ``act_dim`` numbers each
    (Discrete actions: one-hot, ``act_dim = n``); None if no whole frame size fits.
    """
    actions = (history_length - 1) * act_dim if with_actions else 0
    frame_dim, rest = divmod(obs_dim - actions, history_length)
    return int(frame_dim) if frame_dim >= 1 and not rest else None


class WindowDifferences:
    """
    The inputs of a history model: the window, then the differences of its consecutive frames
    ``o_{i+1} - o_i``, which the input normaliser scales to unit variance like every other input (in the raw window a
    velocity is the small difference of two large, nearly equal numbers, which a network learns to read slowly).

    :param history_length: frames in the window
    :param frame_dim: size of one frame
    """

    def __init__(self, history_length: int, frame_dim: int) -> None:
        self.history_length = int(history_length)
        self.frame_dim = int(frame_dim)

    def __call__(self, obs: th.Tensor) -> th.Tensor:
        frames = obs[..., : self.history_length * self.frame_dim]
        return th.cat([obs, frames[..., self.frame_dim :] - frames[..., : -self.frame_dim]], dim=-1)


class EnsembleDynamicsModel(nn.Module):
    """
    Ensemble of probabilistic (or deterministic) MLPs predicting ``(next_obs - obs, reward)`` and optionally a
    termination logit, as in PETS (https://arxiv.org/abs/1805.12114) and MBPO (https://arxiv.org/abs/1906.08253).

    All members run in one batched operation per layer. Discrete actions are one-hot encoded; Box actions pass
    through. Inputs and targets are normalised by :class:`Normalizer` buffers fitted in :meth:`fit`.

    :param observation_space: a flat Box observation space
    :param action_space: a Box or Discrete action space
    :param n_members: number of ensemble members
    :param n_elites: number of members used for predictions, chosen by holdout error after each fit
    :param hidden_sizes: hidden layer sizes of each member
    :param activation: activation name (SiLU by default, as PETS and MBPO)
    :param probabilistic: Gaussian head (mean and log-variance, trained by NLL) if True, else deterministic (MSE)
    :param n_components: number ``K`` of Gaussian components of each member's head. 1 (default) is the single
        Gaussian (or, with ``probabilistic=False``, the MSE head). ``K > 1`` needs ``probabilistic=True`` and makes
        each member a mixture density network (Bishop 1994, "Mixture Density Networks",
        https://publications.aston.ac.uk/id/eprint/373/): per input, ``K`` means, ``K`` log-variances (each under
        the same learned soft bounds as the single Gaussian) and ``K`` mixture logits, trained by the mixture's
        negative log-likelihood. The mixture weights are one categorical per input, shared by all target dimensions
        (state difference and reward): a component is one joint outcome of the transition, such as "the contact
        happened" or "the switch flipped", so the dimensions of a sample stay consistent with each other. Use it
        for multimodal transitions (contacts, stochastic switches), where one Gaussian (and the MSE head) predicts
        the conditional mean, a state between the outcomes that never occurs. :meth:`sample` draws a component,
        then the Gaussian; with ``deterministic=True`` it returns the mean of the most likely component, not the
        mixture's mean. :meth:`forward` (and the ensemble disagreement) see the mixture's mean and total variance.
        The fit's early stopping and elite selection watch the holdout NLL instead of the holdout MSE
        (:func:`~sb3_mbrl.common.models.trainer.fit_dynamics_model`)
    :param learn_reward: also predict the reward
    :param learn_termination: also learn a termination classifier (used when no ``termination_fn`` is given): a
        separate ensemble of small MLPs on ``(obs, action, next_obs)``, fed the predicted next observation when
        imagining
    :param termination_hidden_sizes: hidden layer sizes of the termination classifier
    :param termination_pos_weight: weight of the terminal (positive) rows in the classifier's cross-entropy;
        terminations are rare, and values above 1 trade missed terminations for false ones
    :param termination_fn: known or user termination function ``(obs, action, next_obs) -> bool tensor``;
        overrides the learned head
    :param reward_fn: known or user reward function ``(obs, action, next_obs) -> float tensor``; overrides the
        learned reward
    :param weight_decays: per-layer L2 coefficients (see :class:`EnsembleMLP`)
    :param max_logvar_init: initial soft upper bound of the log-variance (learned, PETS appendix A.1)
    :param min_logvar_init: initial soft lower bound of the log-variance (learned)
    :param logvar_bound_coef: coefficient of the bound regulariser ``sum(max_logvar) - sum(min_logvar)``
    :param nll_beta: ``beta`` of the beta-NLL loss of the single Gaussian head (Seitzer et al. 2022, "On the Pitfalls
        of Heteroscedastic Uncertainty Estimation with Probabilistic Neural Networks",
        https://arxiv.org/abs/2203.09168): each target dimension's NLL term is weighted by its predicted variance to
        the power ``beta``, held constant in the gradient. 0 (default) is the plain Gaussian NLL. The plain NLL lets
        the network explain a hard row (a rare large reward, a discontinuous transition) by a large variance instead
        of fitting its mean, so such rows stay badly fitted. ``beta=1`` gives the mean the MSE head's gradient and
        keeps the learned variances; the paper recommends ``beta=0.5``, a compromise (measured on one-hot
        CliffWalking-v1 transitions: docs/api/models.rst). Used only with ``probabilistic=True`` and
        ``n_components=1``
    :param learning_rate: Adam learning rate of the model's optimiser (``self.optimizer``)
    :param device: torch device (``"auto"`` picks CUDA when available)
    :param autocast_dtype: None (float32, default) or ``torch.bfloat16`` / ``torch.float16``: run the ensemble's
        layers under ``torch.autocast`` in training and prediction (parameters, optimiser state, normalisers and
        outputs stay float32). On CPUs with bf16 matrix units (AMX) this about halves a train step and rollouts
        (``benchmarks/model_throughput.py``); the Pendulum fit test checks the accuracy it keeps. A plain attribute:
        it can be changed at any time and is not saved with the parameters.
    :param obs_preprocess: optional map ``(batch, obs_dim) -> (batch, d)`` applied to observations before they enter
        the networks (PETS's ``obs_preproc``), e.g. an unwrapped angle replaced by its sine and cosine
        (:func:`sb3_mbrl.common.tasks.cartpole_swingup_obs_preprocess`). The model still predicts
        ``next_obs - obs`` in the env's own coordinates; only the network inputs change. A module-level function
        (it is pickled with the algorithm).
    :param history_length: ``k > 1`` makes this a **history (window) model** for partially observed tasks: the
        observations are the windows of :class:`~sb3_mbrl.common.envs.HistoryObservation` (the last ``k`` frames,
        oldest first, then with ``history_actions`` the ``k - 1`` actions between them). The networks see the whole
        window and the action, but predict only the newest frame's change (and the reward); the next window is the
        old one shifted by one frame, with the predicted frame and the action appended. The older frames are copied,
        not predicted, so an imagined window stays a window the env could produce; a model of the frame-stacked
        observation as one vector (``history_length=1`` on the same env) predicts every frame and lets the copies
        drift apart. 1 (default): the observation is the state
    :param history_differences: a history model also feeds its networks the differences of consecutive frames
        (:class:`WindowDifferences`, normalised like the other inputs), from which velocities are read at once; used
        only with ``history_length > 1``
    :param history_actions: the windows hold the ``k - 1`` past actions (``HistoryObservation(include_actions=True)``,
        its default); used only with ``history_length > 1``
    :param actions_rescaled: Box actions reach the model rescaled to ``[-1, 1]``, as SB3's off-policy agents store
        them (MBPO and the other off-policy agents set it); the history model maps an action back to the env's
        units before it appends it to the window (clipped to the action space's bounds either way, as
        :class:`~sb3_mbrl.common.envs.HistoryObservation` clips). Used only with ``history_length > 1`` and Box actions
    """

    elite_idx: th.Tensor  # a buffer registered in __init__ (nn.Module's __getattr__ returns ``Tensor | Module``)
    _action_low: th.Tensor  # buffers of a history model with Box actions (the bounds it clips appended actions to)
    _action_high: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        n_members: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        activation: str = "silu",
        probabilistic: bool = True,
        learn_reward: bool = True,
        learn_termination: bool = False,
        termination_hidden_sizes: Sequence[int] = (64, 64),
        termination_pos_weight: float = 1.0,
        termination_fn: TerminationFn | None = None,
        reward_fn: RewardFn | None = None,
        weight_decays: Sequence[float] | None = None,
        max_logvar_init: float = 0.5,
        min_logvar_init: float = -10.0,
        logvar_bound_coef: float = 0.01,
        nll_beta: float = 0.0,
        learning_rate: float = 1e-3,
        device: th.device | str = "auto",
        autocast_dtype: th.dtype | None = None,
        obs_preprocess: Callable[[th.Tensor], th.Tensor] | None = None,
        n_components: int = 1,
        history_length: int = 1,
        history_actions: bool = True,
        actions_rescaled: bool = False,
        history_differences: bool = True,
    ) -> None:
        # the constructor's arguments, so that a saved agent can rebuild the model before loading its state dict
        # (DynamicsModelSaveMixin); taken first, before any other local exists
        init_kwargs = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        super().__init__()
        self.init_kwargs: dict[str, Any] = init_kwargs
        if autocast_dtype not in (None, th.float32, th.bfloat16, th.float16):
            raise ValueError(f"autocast_dtype must be None, torch.bfloat16 or torch.float16, got {autocast_dtype}")
        self.autocast_dtype = None if autocast_dtype == th.float32 else autocast_dtype
        check_model_based_spaces(observation_space, action_space, "The dynamics model", kind="model")
        if not 1 <= n_elites <= n_members:
            raise ValueError(f"n_elites must be in [1, n_members={n_members}], got {n_elites}")
        if not learn_reward and reward_fn is None:
            raise ValueError("The model needs either learn_reward=True or a reward_fn")
        if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or n_components < 1:
            raise ValueError(
                f"n_components must be an integer >= 1 (1: a single Gaussian per member), got {n_components!r}"
            )
        if n_components > 1 and not probabilistic:
            raise ValueError(
                f"n_components={n_components} (a Gaussian mixture head) needs probabilistic=True: pass "
                "probabilistic=True, or n_components=1 for the deterministic (MSE) head"
            )
        self.n_components = int(n_components)
        self.observation_space = observation_space
        self.action_space = action_space
        # checked above: Box observations, Box or Discrete actions
        self.obs_dim = int(np.prod(cast(spaces.Box, observation_space).shape))
        self.discrete_actions = isinstance(action_space, spaces.Discrete)
        self.act_dim = (
            int(action_space.n) if isinstance(action_space, spaces.Discrete)
            else int(np.prod(cast(spaces.Box, action_space).shape))
        )
        self.n_members = n_members
        self.n_elites = n_elites
        self.probabilistic = probabilistic
        self.learn_reward = learn_reward
        self.learn_termination = learn_termination
        self.termination_fn = termination_fn
        self.reward_fn = reward_fn
        self.logvar_bound_coef = logvar_bound_coef
        if not 0.0 <= nll_beta <= 1.0:
            raise ValueError(f"nll_beta must be in [0, 1] (0: the plain Gaussian NLL, 1: means fitted as by MSE): {nll_beta}")
        if nll_beta > 0 and (not probabilistic or n_components > 1):
            raise ValueError(
                "nll_beta weighs the single Gaussian head's NLL: it needs probabilistic=True and n_components=1 "
                f"(got probabilistic={probabilistic}, n_components={n_components}); pass nll_beta=0"
            )
        self.nll_beta = float(nll_beta)
        if termination_pos_weight <= 0:
            raise ValueError(f"termination_pos_weight must be > 0, got {termination_pos_weight}")
        self.termination_pos_weight = float(termination_pos_weight)
        self.learning_rate = learning_rate

        self.obs_preprocess = obs_preprocess
        self.input_obs_dim = self.obs_dim
        if obs_preprocess is not None:
            if learn_termination:
                raise ValueError(
                    "obs_preprocess cannot be combined with learn_termination=True (the termination classifier reads "
                    "raw observations); pass a termination_fn instead"
                )
            probe = obs_preprocess(th.zeros(2, self.obs_dim))
            if not isinstance(probe, th.Tensor) or probe.dim() != 2 or probe.shape[0] != 2:
                raise ValueError(
                    "obs_preprocess must map a (batch, obs_dim) tensor to a (batch, d) tensor; on a (2, "
                    f"{self.obs_dim}) input it returned {getattr(probe, 'shape', type(probe).__name__)}"
                )
            self.input_obs_dim = int(probe.shape[1])
        self.in_dim = self.input_obs_dim + self.act_dim
        self._setup_history(history_length, history_actions, actions_rescaled, obs_preprocess, history_differences)
        self.target_dim = self.delta_dim + int(learn_reward)
        if self.n_components > 1:
            # K means, then K log-variances (each K x target_dim, component-major), then K mixture logits
            out_dim = 2 * self.n_components * self.target_dim + self.n_components
        else:
            out_dim = self.target_dim * (2 if probabilistic else 1)
        self.net = EnsembleMLP(n_members, self.in_dim, out_dim, hidden_sizes, activation, weight_decays)
        if learn_termination:
            self.term_net = EnsembleMLP(
                n_members, self.in_dim + self.obs_dim, 1, termination_hidden_sizes, activation,
                [0.0] * (len(termination_hidden_sizes) + 1),
            )
        if probabilistic:
            self.max_logvar = nn.Parameter(th.full((1, 1, self.target_dim), float(max_logvar_init)))
            self.min_logvar = nn.Parameter(th.full((1, 1, self.target_dim), float(min_logvar_init)))
        self.input_normalizer = Normalizer(self.in_dim)
        self.target_normalizer = Normalizer(self.target_dim)
        self.register_buffer("elite_idx", th.arange(n_elites, dtype=th.long))
        # rows per forward pass in sample(): bigger batches are split into chunks of this size
        self.sample_chunk_rows = 4096
        self.device = get_device(device)
        self.to(self.device)
        # The per-layer L2 penalties 0.5 * wd * ||W||^2 (MBPO) enter as Adam's (coupled) weight decay, whose update
        # adds wd * W to the gradient: the same step as differentiating the penalty, without its forward/backward.
        decayed = [layer.weight for layer in self.net.layers]
        groups: list[dict[str, Any]] = [
            {"params": [layer.weight], "weight_decay": layer.weight_decay} for layer in self.net.layers
        ]
        rest = [p for p in self.parameters() if all(p is not w for w in decayed)]
        groups.append({"params": rest, "weight_decay": 0.0})
        self.optimizer = make_adam(groups, learning_rate, self.device)

    def _setup_history(
        self, history_length: Any, history_actions: bool, actions_rescaled: bool, obs_preprocess: Any,
        history_differences: bool,
    ) -> None:
        """The window layout of a history model (``history_length > 1``): frame size, slices and action bounds."""
        if isinstance(history_length, bool) or not isinstance(history_length, (int, np.integer)) or history_length < 1:
            raise ValueError(f"history_length must be an integer >= 1 (1: no history window), got {history_length!r}")
        self.history_length = k = int(history_length)
        self.history_actions = bool(history_actions) and k > 1
        self.actions_rescaled = bool(actions_rescaled)
        self.frame_dim = self.obs_dim
        self.history_differences = False
        if k > 1:
            frame_dim = window_frame_dim(self.obs_dim, self.act_dim, k, self.history_actions)
            if frame_dim is None:
                layout = f"{k} frames" + (f" and {k - 1} actions of size {self.act_dim}" if self.history_actions else "")
                raise ValueError(
                    f"history_length={k}: an observation of size {self.obs_dim} is not a window of {layout}. Wrap the "
                    f"env in sb3_mbrl.common.envs.HistoryObservation(env, history_length={k}, include_actions="
                    f"{self.history_actions}) (or pass the history_length and history_actions it was built with)"
                )
            if obs_preprocess is not None:
                raise ValueError("obs_preprocess cannot be combined with history_length > 1: pass one or the other")
            self.frame_dim = frame_dim
            self.history_differences = bool(history_differences)
            if self.history_differences:  # the networks' inputs: the window and its frame differences
                self.obs_preprocess = WindowDifferences(k, self.frame_dim)
                self.input_obs_dim = self.obs_dim + (k - 1) * self.frame_dim
                self.in_dim = self.input_obs_dim + self.act_dim
            self._clip_actions = False
            if self.history_actions and not self.discrete_actions:
                box = cast(spaces.Box, self.action_space)
                low, high = box.low.reshape(-1).astype(np.float32), box.high.reshape(-1).astype(np.float32)
                finite = bool(np.all(np.isfinite(low)) and np.all(np.isfinite(high)))
                if self.actions_rescaled and not finite:
                    raise ValueError("actions_rescaled=True needs a Box action space with finite bounds")
                # the window holds the env's action clipped to its bounds (HistoryObservation): so does the model's
                self._clip_actions = finite
                self.register_buffer("_action_low", th.as_tensor(low), persistent=False)
                self.register_buffer("_action_high", th.as_tensor(high), persistent=False)
        # the size of the predicted state change: the newest frame of a window, else the whole observation
        self.delta_dim = self.frame_dim if k > 1 else self.obs_dim

    def delta_of(self, obs: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """The state change the model predicts: ``next_obs - obs``, or for a history model that of the newest frame."""
        if self.history_length == 1:
            return next_obs - obs
        newest = slice((self.history_length - 1) * self.frame_dim, self.history_length * self.frame_dim)
        return next_obs[..., newest] - obs[..., newest]

    def next_obs_of(self, obs: th.Tensor, action: th.Tensor, delta: th.Tensor) -> th.Tensor:
        """
        The next observation from a predicted state change (the inverse of :meth:`delta_of`): ``obs + delta``, or for
        a history model the window shifted by one frame, with the new frame (newest + ``delta``) and, if the window
        holds actions, ``action`` appended.

        :param obs: raw observations ``(..., obs_dim)``
        :param action: encoded actions ``(..., act_dim)`` (:meth:`encode_action`: one-hot for Discrete)
        :param delta: ``(..., delta_dim)``
        """
        if self.history_length == 1:
            return obs + delta
        k, d = self.history_length, self.frame_dim
        frames = obs[..., : k * d]
        parts = [frames[..., d:], frames[..., (k - 1) * d :] + delta]
        if self.history_actions:
            if self._clip_actions:
                low, high = self._action_low, self._action_high
                if self.actions_rescaled:
                    action = low + 0.5 * (action + 1.0) * (high - low)  # SB3's unscale_action
                action = action.clamp(min=low, max=high)
            parts += [obs[..., k * d + self.act_dim :], action]
        return th.cat(parts, dim=-1)

    # ------------------------------------------------------------------ encoding

    def _as_tensor(self, x: th.Tensor | np.ndarray, name: str) -> th.Tensor:
        if isinstance(x, np.ndarray):
            x = th.as_tensor(x)
        if not isinstance(x, th.Tensor):
            raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")
        return x.to(self.device)

    def encode_obs(self, obs: th.Tensor | np.ndarray) -> th.Tensor:
        obs = self._as_tensor(obs, "obs")
        if obs.dim() != 2 or obs.shape[1] != self.obs_dim:
            obs = obs.reshape(obs.shape[0], -1) if obs.dim() > 2 else obs
            if obs.dim() != 2 or obs.shape[1] != self.obs_dim:
                raise ValueError(f"obs must have shape (batch, {self.obs_dim}), got {tuple(obs.shape)}")
        if not th.is_floating_point(obs):
            raise ValueError(f"obs must be floating point, got {obs.dtype}")
        return obs.float()

    def encode_action(self, action: th.Tensor | np.ndarray) -> th.Tensor:
        """Actions as model input: one-hot for Discrete spaces, floats of shape ``(batch, act_dim)`` for Box."""
        action = self._as_tensor(action, "action")
        if self.discrete_actions:
            if action.dim() == 2 and action.shape[1] == self.act_dim and th.is_floating_point(action):
                return action.float()  # already one-hot
            if action.dim() == 2 and action.shape[1] == 1:
                action = action[:, 0]
            if action.dim() != 1:
                raise ValueError(
                    f"Discrete actions must have shape (batch,) or (batch, 1) of indices, or be one-hot (batch, "
                    f"{self.act_dim}); got {tuple(action.shape)}"
                )
            return F.one_hot(action.long(), self.act_dim).float()
        if action.dim() == 1 and self.act_dim == 1:
            action = action[:, None]
        if action.dim() != 2 or action.shape[1] != self.act_dim:
            raise ValueError(f"actions must have shape (batch, {self.act_dim}), got {tuple(action.shape)}")
        if not th.is_floating_point(action):
            raise ValueError(f"Box actions must be floating point, got {action.dtype}")
        return action.float()

    def make_inputs(self, obs: th.Tensor | np.ndarray, action: th.Tensor | np.ndarray) -> th.Tensor:
        obs, action = self.encode_obs(obs), self.encode_action(action)
        if obs.shape[0] != action.shape[0]:
            raise ValueError(f"obs and actions have different batch sizes: {obs.shape[0]} vs {action.shape[0]}")
        return self._cat_inputs(obs, action)

    def _cat_inputs(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Network inputs (before normalisation): preprocessed observations and encoded actions."""
        if self.obs_preprocess is not None:
            obs = self.obs_preprocess(obs)
        return th.cat([obs, action], dim=-1)

    def make_targets(
        self, obs: th.Tensor | np.ndarray, next_obs: th.Tensor | np.ndarray, reward: th.Tensor | np.ndarray | None
    ) -> th.Tensor:
        obs, next_obs = self.encode_obs(obs), self.encode_obs(next_obs)
        targets = [self.delta_of(obs, next_obs)]
        if self.learn_reward:
            if reward is None:
                raise ValueError("learn_reward=True needs rewards to fit the model")
            reward = self._as_tensor(reward, "reward").float().reshape(-1, 1)
            if reward.shape[0] != obs.shape[0]:
                raise ValueError(f"rewards must have one entry per row ({obs.shape[0]}), got {reward.shape[0]}")
            targets.append(reward)
        return th.cat(targets, dim=-1)

    # ------------------------------------------------------------------ network

    def termination_logits(
        self, x_norm: th.Tensor, next_obs: th.Tensor, members: th.Tensor | None = None
    ) -> th.Tensor:
        """
        Logits of the learned termination classifier.

        :param x_norm: normalised inputs ``(n, batch, in_dim)`` or ``(batch, in_dim)``
        :param next_obs: raw next observations, same leading shape with ``obs_dim`` features
        :param members: members to evaluate (default: all)
        :return: ``(n, batch)``
        """
        obs_mean = self.input_normalizer.mean[: self.obs_dim]
        obs_std = self.input_normalizer.std[: self.obs_dim]
        next_norm = (next_obs - obs_mean) / obs_std
        if x_norm.dim() == 2 and next_norm.dim() == 3:
            x_norm = x_norm.unsqueeze(0).expand(next_norm.shape[0], -1, -1)
        if next_norm.dim() == 2 and x_norm.dim() == 3:
            next_norm = next_norm.unsqueeze(0).expand(x_norm.shape[0], -1, -1)
        return self.term_net(th.cat([x_norm, next_norm], dim=-1), members)[..., 0]

    def _net_out(self, x_norm: th.Tensor, members: th.Tensor | None) -> th.Tensor:
        if self.autocast_dtype is not None:
            with th.autocast(self.device.type, dtype=self.autocast_dtype):
                out = self.net(x_norm, members)
            return out.float()
        return self.net(x_norm, members)

    def _bound_logvar(self, logvar: th.Tensor) -> th.Tensor:
        # Soft bounds on the log-variance (PETS, appendix A.1), shared by all components of a mixture.
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        return self.min_logvar + F.softplus(logvar - self.min_logvar)

    def forward(self, x_norm: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor | None]:
        """
        Raw network outputs in normalised target space.

        With a mixture head (``n_components > 1``) these are the mixture's moments: its mean and the log of its total
        variance (law of total variance, ``sum_k w_k (var_k + (mu_k - mu)^2)``), so that whatever reads a mean or a
        variance from the model (holdout MSE, ensemble disagreement, ``propagation="mean"``) keeps working;
        :meth:`mixture_params` gives the components.

        :param x_norm: normalised inputs ``(n, batch, in_dim)`` or ``(batch, in_dim)``
        :param members: members to evaluate (default: all)
        :return: mean ``(n, batch, target_dim)`` and log-variance (None if deterministic)
        """
        if self.n_components > 1:
            return self._mixture_moments(*self.mixture_params(x_norm, members))
        out = self._net_out(x_norm, members)
        t = self.target_dim
        mean = out[..., :t]
        logvar = None
        if self.probabilistic:
            logvar = self._bound_logvar(out[..., t : 2 * t])
        return mean, logvar

    def mixture_params(
        self, x_norm: th.Tensor, members: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        The Gaussian components of each member's predictive distribution, in normalised target space (for the single
        Gaussian head, one component of weight 1).

        :param x_norm: normalised inputs ``(n, batch, in_dim)`` or ``(batch, in_dim)``
        :param members: members to evaluate (default: all)
        :return: means ``(n, batch, K, target_dim)``, bounded log-variances ``(n, batch, K, target_dim)`` and log
            mixture weights ``(n, batch, K)`` (one categorical per input, shared by the target dimensions)
        """
        if not self.probabilistic:
            raise ValueError("mixture_params needs a probabilistic head (probabilistic=True)")
        if self.n_components == 1:
            mean, logvar = self(x_norm, members)
            assert logvar is not None
            return mean.unsqueeze(-2), logvar.unsqueeze(-2), th.zeros_like(mean[..., :1])
        out = self._net_out(x_norm, members).float()
        k, t = self.n_components, self.target_dim
        means = out[..., : k * t].unflatten(-1, (k, t))
        logvars = self._bound_logvar(out[..., k * t : 2 * k * t].unflatten(-1, (k, t)))
        log_weights = F.log_softmax(out[..., 2 * k * t :], dim=-1)
        return means, logvars, log_weights

    @staticmethod
    def _mixture_moments(
        means: th.Tensor, logvars: th.Tensor, log_weights: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """Mean and log total variance of a mixture (``(..., K, t)`` components, ``(..., K)`` log weights)."""
        weights = log_weights.exp().unsqueeze(-1)
        mean = (weights * means).sum(dim=-2)
        # within-component plus between-component variance: a sum of non-negative terms (no cancellation)
        var = (weights * (logvars.exp() + (means - mean.unsqueeze(-2)) ** 2)).sum(dim=-2)
        return mean, var.log()

    def _mixture_nll(
        self, means: th.Tensor, logvars: th.Tensor, log_weights: th.Tensor, y_norm: th.Tensor
    ) -> th.Tensor:
        """Negative log-likelihood of ``y_norm`` ``(..., t)`` under the mixture, in nats per target dimension."""
        sq = (means - y_norm.unsqueeze(-2)) ** 2 * th.exp(-logvars)
        log_components = -0.5 * (sq + logvars + _LOG_2PI).sum(dim=-1)  # (..., K): log N(y; mu_k, var_k)
        return -th.logsumexp(log_weights + log_components, dim=-1) / self.target_dim

    def nll(self, x_norm: th.Tensor, y_norm: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """
        Negative log-likelihood of the targets under each member's predictive distribution (Gaussian or mixture), in
        nats per target dimension (the joint NLL of a row divided by ``target_dim``), in normalised target units.

        :param x_norm: normalised inputs ``(n, batch, in_dim)`` or ``(batch, in_dim)``
        :param y_norm: normalised targets ``(batch, target_dim)`` or ``(n, batch, target_dim)``
        :param members: members to evaluate (default: all)
        :return: ``(n, batch)``
        """
        return self._mixture_nll(*self.mixture_params(x_norm, members), y_norm)

    def termination_bce(self, x_norm: th.Tensor, y_norm: th.Tensor, terminated: th.Tensor) -> th.Tensor:
        """Per-member binary cross-entropy of the termination classifier, fed the true next observation."""
        # the inputs start with the raw observation (a user's obs_preprocess is refused with learn_termination; a
        # history model's WindowDifferences appends to it), and end with the encoded action
        raw = self.input_normalizer.denormalize(x_norm)
        delta = self.target_normalizer.denormalize(y_norm)[..., : self.delta_dim]
        next_obs = self.next_obs_of(raw[..., : self.obs_dim], raw[..., self.input_obs_dim :], delta)
        term_logit = self.termination_logits(x_norm, next_obs)
        pos_weight = None
        if self.termination_pos_weight != 1.0:
            pos_weight = th.tensor(self.termination_pos_weight, device=term_logit.device)
        return F.binary_cross_entropy_with_logits(
            term_logit, terminated.float(), pos_weight=pos_weight, reduction="none"
        ).mean(dim=1)

    def loss(
        self, x_norm: th.Tensor, y_norm: th.Tensor, terminated: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Training loss on a batch per member.

        :param x_norm: ``(n_members, batch, in_dim)`` normalised inputs
        :param y_norm: ``(n_members, batch, target_dim)`` normalised targets
        :param terminated: ``(n_members, batch)`` termination labels, needed with ``learn_termination``
        :return: the total loss (summed over members, bound regulariser included; the layers' weight decay is not
            in it: ``self.optimizer`` applies it) and the per-member data loss ``(n_members,)``
        """
        total, per_member, _ = self._loss(x_norm, y_norm, terminated)
        return total, per_member

    def _loss(
        self, x_norm: th.Tensor, y_norm: th.Tensor, terminated: th.Tensor | None = None, return_mean: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """:meth:`loss`, and with ``return_mean`` also the predicted mean ``(n_members, batch, target_dim)`` (of the
        mixture with a mixture head), with its gradient, from which the multi-step loss of the fit rolls on."""
        mean: th.Tensor | None = None
        if self.n_components > 1:
            # the mixture's NLL per target dimension (logsumexp over the components), in the units of the single
            # Gaussian's loss below: 2 * NLL - log(2 pi) is that loss for K = 1, so logvar_bound_coef weighs the same
            params = self.mixture_params(x_norm)
            nll = self._mixture_nll(*params, y_norm)
            per_member = (2.0 * nll - _LOG_2PI).mean(dim=1)
            if return_mean:
                mean = self._mixture_moments(*params)[0]
        else:
            mean, logvar = self(x_norm)
            if logvar is not None:  # the Gaussian head
                inv_var = th.exp(-logvar)
                elementwise = ((mean - y_norm) ** 2) * inv_var + logvar
                if self.nll_beta > 0:  # beta-NLL: weight by var ** beta, without its gradient
                    elementwise = elementwise * th.exp(self.nll_beta * logvar).detach()
                per_member = elementwise.mean(dim=(1, 2))
            else:
                per_member = ((mean - y_norm) ** 2).mean(dim=(1, 2))
        if self.learn_termination:
            if terminated is None:
                raise ValueError("learn_termination=True needs termination labels")
            per_member = per_member + self.termination_bce(x_norm, y_norm, terminated)
        total = per_member.sum()  # the weight decay is applied by the optimiser (see __init__)
        if self.probabilistic:
            total = total + self.logvar_bound_coef * (self.max_logvar.sum() - self.min_logvar.sum())
        return total, per_member.detach(), mean

    # ------------------------------------------------------------------ prediction

    def _randperm(self, n: int, generator: th.Generator | None) -> th.Tensor:
        gen_device = generator.device if generator is not None else self.device
        return th.randperm(n, generator=generator, device=gen_device).to(self.device)

    def _assign_and_forward(
        self, x_norm: th.Tensor, propagation: str, generator: th.Generator | None
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """Run each row through one elite: row ``r`` (after a random permutation for ``random``) uses elite
        ``r % n_elites``. Rows are grouped so that each elite sees one contiguous block (one batched matmul)."""
        mean, logvar = self._assign_rows(x_norm, propagation, generator, self.forward)
        assert mean is not None
        return mean, logvar

    def _assign_rows(
        self,
        x_norm: th.Tensor,
        propagation: str,
        generator: th.Generator | None,
        head: Callable[[th.Tensor, th.Tensor], tuple[th.Tensor | None, ...]],
    ) -> tuple[th.Tensor | None, ...]:
        """:meth:`_assign_and_forward` for any head ``(grouped inputs, members) -> tensors (n, batch, ...)``."""
        batch = x_norm.shape[0]
        n = self.n_elites
        perm = None
        if propagation == "random":
            perm = self._randperm(batch, generator)
            x_norm = x_norm[perm]
        rows = -(-batch // n) * n
        if rows != batch:
            x_norm = th.cat([x_norm, x_norm[-1:].expand(rows - batch, -1)], dim=0)
        grouped = x_norm.view(rows // n, n, -1).transpose(0, 1)  # (n_elites, rows / n, in)
        outputs = head(grouped, self.elite_idx)

        def ungroup(t: th.Tensor) -> th.Tensor:
            t = t.transpose(0, 1).reshape(rows, *t.shape[2:])[:batch]
            if perm is not None:
                t = th.empty_like(t).index_copy_(0, perm, t)
            return t

        return tuple(ungroup(t) if t is not None else None for t in outputs)

    def _mixture_rows(
        self,
        x_norm: th.Tensor,
        propagation: str,
        deterministic: bool,
        generator: th.Generator | None,
        return_disagreement: bool,
    ) -> tuple[th.Tensor, th.Tensor | None, th.Tensor | None]:
        """
        :meth:`_sample`'s choice of member and component per row for a mixture head: the mean and log-variance of
        the chosen component (log-variance None where no noise is to be added) and the disagreement.
        """
        disagreement = None
        if propagation == "mean" or return_disagreement:
            means, logvars, log_w = self.mixture_params(x_norm, self.elite_idx)  # (n_elites, batch, K, ...)
            mix_mean = self._mixture_moments(means, logvars, log_w)[0]
            if return_disagreement:
                disagreement = mix_mean.std(dim=0, unbiased=False).mean(dim=-1)
            if propagation == "mean":
                return mix_mean.mean(dim=0), None, disagreement  # the expectation: the elites' mixture means
            members = th.arange(x_norm.shape[0], device=self.device) % self.n_elites
            if propagation == "random":
                members = members[self._randperm(x_norm.shape[0], generator)]
            rows = th.arange(x_norm.shape[0], device=self.device)
            means, logvars, log_w = means[members, rows], logvars[members, rows], log_w[members, rows]
        else:
            means, logvars, log_w = cast(
                tuple[th.Tensor, th.Tensor, th.Tensor],
                self._assign_rows(x_norm, propagation, generator, self.mixture_params),
            )
        if deterministic:
            # the most likely component's mean: the mixture's mean is the conditional mean the head exists to avoid
            component = log_w.argmax(dim=-1)
        else:
            gen_device = generator.device if generator is not None else self.device
            u = th.rand((x_norm.shape[0], 1), generator=generator, device=gen_device).to(self.device)
            component = (log_w.exp().cumsum(dim=-1) < u).sum(dim=-1).clamp_max(self.n_components - 1)
        index = component[:, None, None].expand(-1, 1, self.target_dim)
        mean = means.gather(1, index)[:, 0]
        return mean, (None if deterministic else logvars.gather(1, index)[:, 0]), disagreement

    @th.no_grad()
    def sample(
        self,
        obs: th.Tensor | np.ndarray,
        action: th.Tensor | np.ndarray,
        propagation: str = "random",
        deterministic: bool = False,
        generator: th.Generator | None = None,
        return_disagreement: bool = False,
    ) -> ModelSample:
        """
        Imagine one step for a batch of rows.

        :param obs: ``(batch, obs_dim)``
        :param action: ``(batch, act_dim)`` (Box), indices ``(batch,)`` or one-hot (Discrete)
        :param propagation: ``"random"``: a random elite per row at each call (TS1, MBPO); ``"fixed"``: row ``r``
            always uses elite ``r % n_elites`` (TS-infinity, PETS, when the row order is kept for the rollout);
            ``"mean"``: the mean of the elites' predicted means (expectation, no sampling noise; with a mixture head
            the elites' mixture means, the conditional mean of a multimodal transition: use ``"fixed"`` or
            ``"random"`` to keep its modes)
        :param deterministic: use the predicted mean instead of sampling from the Gaussian head. With a mixture head
            (``n_components > 1``) the row's component is drawn from the mixture weights, then its Gaussian; with
            ``deterministic=True`` the row gets the mean of its most likely component (a mode of the prediction), not
            the mixture's mean
        :param generator: torch generator for reproducible sampling (default: torch's global RNG)
        :param return_disagreement: also return, per row, the std across elites of their predicted means (mixture
            means with a mixture head; normalised target units, averaged over dimensions): an epistemic-uncertainty
            signal. Costs a forward pass of every elite on every row.
        :return: :class:`ModelSample`
        """
        if propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}")
        obs_t = self.encode_obs(obs)
        act_t = self.encode_action(action)
        if obs_t.shape[0] != act_t.shape[0]:
            raise ValueError(f"obs and actions have different batch sizes: {obs_t.shape[0]} vs {act_t.shape[0]}")
        chunk = self.sample_chunk_rows
        if obs_t.shape[0] > chunk:
            # Large batches in chunks whose activations stay in cache (measured 1.7x faster at 100k rows than one
            # batch). For "fixed", a row keeps elite (row % n_elites) only if chunks are multiples of n_elites.
            chunk -= chunk % self.n_elites
            parts = [
                self._sample(obs_t[i : i + chunk], act_t[i : i + chunk], propagation, deterministic, generator,
                             return_disagreement)
                for i in range(0, obs_t.shape[0], chunk)
            ]
            return ModelSample._make(  # disagreement is None in every part or in none
                th.cat([cast(th.Tensor, p[j]) for p in parts]) if parts[0][j] is not None else None for j in range(4)
            )
        return self._sample(obs_t, act_t, propagation, deterministic, generator, return_disagreement)

    def _sample(
        self,
        obs_t: th.Tensor,
        act_t: th.Tensor,
        propagation: str,
        deterministic: bool,
        generator: th.Generator | None,
        return_disagreement: bool,
    ) -> ModelSample:
        x_norm = self.input_normalizer.normalize(self._cat_inputs(obs_t, act_t))
        disagreement = None
        logvar: th.Tensor | None
        if self.n_components > 1:
            mean, logvar, disagreement = self._mixture_rows(
                x_norm, propagation, deterministic, generator, return_disagreement
            )
        elif propagation == "mean" or return_disagreement:
            mean_all, logvar_all = self(x_norm, self.elite_idx)  # (n_elites, batch, ...)
            if return_disagreement:
                disagreement = mean_all.std(dim=0, unbiased=False).mean(dim=-1)
            if propagation == "mean":
                mean = mean_all.mean(dim=0)
                logvar = None
                deterministic = True
            else:
                members = th.arange(x_norm.shape[0], device=self.device) % self.n_elites
                if propagation == "random":
                    members = members[self._randperm(x_norm.shape[0], generator)]
                rows = th.arange(x_norm.shape[0], device=self.device)
                mean = mean_all[members, rows]
                logvar = logvar_all[members, rows] if logvar_all is not None else None
        else:
            mean, logvar = self._assign_and_forward(x_norm, propagation, generator)

        std_t = self.target_normalizer.std
        pred = self.target_normalizer.denormalize(mean)
        if self.probabilistic and not deterministic and logvar is not None:
            gen_device = generator.device if generator is not None else self.device
            noise = th.randn(pred.shape, generator=generator, device=gen_device).to(self.device)
            pred = pred + th.exp(0.5 * logvar) * std_t * noise
        if not th.isfinite(pred).all():
            bad = int((~th.isfinite(pred)).any(dim=-1).sum())
            raise ModelPredictionError(
                f"The dynamics model predicted NaN/inf for {bad} of {pred.shape[0]} rows. Its last fit probably "
                "diverged: check the training data for extreme values, lower the model learning rate, or refit."
            )
        next_obs = self.next_obs_of(obs_t, act_t, pred[:, : self.delta_dim])
        batch_shape = (obs_t.shape[0],)
        if self.reward_fn is not None:
            reward = check_fn_output(self.reward_fn(obs_t, act_t, next_obs), batch_shape, "reward_fn", "reward")
        else:
            reward = pred[:, self.delta_dim]
        if self.termination_fn is not None:
            terminated = check_fn_output(
                self.termination_fn(obs_t, act_t, next_obs), batch_shape, "termination_fn", "termination"
            )
        elif self.learn_termination:
            # mean over elites of the classifier's logit on the imagined next observation
            terminated = self.termination_logits(x_norm, next_obs, self.elite_idx).mean(dim=0) > 0.0
        else:
            terminated = th.zeros(batch_shape, dtype=th.bool, device=self.device)
        return ModelSample(next_obs, reward, terminated, disagreement)

    # ------------------------------------------------------------------ fitting

    def fit(
        self,
        obs: th.Tensor | np.ndarray,
        actions: th.Tensor | np.ndarray,
        next_obs: th.Tensor | np.ndarray,
        rewards: th.Tensor | np.ndarray | None = None,
        terminations: th.Tensor | np.ndarray | None = None,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 5000,
        max_epochs: int | None = None,
        max_steps: int | None = None,
        min_steps: int = 0,
        patience: int = 5,
        improvement_threshold: float = 0.01,
        max_time_s: float | None = None,
        bootstrap: bool = True,
        refit_normalizers: bool = True,
        logger: Logger | None = None,
        generator: th.Generator | None = None,
        successors: th.Tensor | np.ndarray | None = None,
        multi_step: int = 1,
        multi_step_discount: float = 0.5,
        recency_half_life: float | None = None,
    ) -> dict[str, float]:
        """
        Fit the model on transitions (warm-starting from its current weights): every argument is that of
        :func:`sb3_mbrl.common.models.trainer.fit_dynamics_model`, which documents them (``multi_step=K``: a
        ``K``-step open-loop training loss along the episodes, weighted ``multi_step_discount ** j`` per step;
        ``recency_half_life=H``: rows weighted ``0.5 ** (age / H)``, age in rows from the newest, for non-stationary
        dynamics).

        :return: the fit's metrics (``holdout_mse``, ``epochs``, ``train_steps``, ...)
        """
        return fit_dynamics_model(
            self, obs, actions, next_obs, rewards, terminations, batch_size=batch_size, holdout_ratio=holdout_ratio,
            max_holdout=max_holdout, max_epochs=max_epochs, max_steps=max_steps, min_steps=min_steps,
            patience=patience, improvement_threshold=improvement_threshold, max_time_s=max_time_s,
            bootstrap=bootstrap, refit_normalizers=refit_normalizers, logger=logger, generator=generator,
            successors=successors, multi_step=multi_step, multi_step_discount=multi_step_discount,
            recency_half_life=recency_half_life,
        )

    @th.no_grad()
    def evaluate(
        self,
        obs: th.Tensor | np.ndarray,
        action: th.Tensor | np.ndarray,
        next_obs: th.Tensor | np.ndarray,
        reward: th.Tensor | np.ndarray | None = None,
    ) -> dict[str, float]:
        """
        One-step prediction quality of the elites' mean on held-out transitions.

        :return: ``mse`` (of the elites' mean prediction, the expectation of ``propagation="mean"``; normalised
            target units), ``r2_delta`` (R^2 of that prediction's state difference, averaged over dimensions),
            ``r2_reward`` (if the reward is learned); with a probabilistic head ``nll``: the negative log-likelihood
            of the true targets under the elites' predictive distribution (the equal-weight mixture of the elites'
            Gaussians or Gaussian mixtures, which :meth:`sample` draws from with ``propagation="random"``), in nats
            per target dimension (a row's joint NLL divided by ``target_dim``), in the units of the targets
            (``next_obs - obs`` and reward), averaged over rows; with a mixture head also ``mse_mode``: the mean
            over elites of the MSE of each elite's most likely component mean, the prediction of
            ``deterministic=True`` with ``propagation="fixed"`` or ``"random"`` (normalised target units; on a
            multimodal transition it is larger than ``mse``, which the conditional mean minimises)
        """
        x = self.input_normalizer.normalize(self.make_inputs(obs, action))
        y = self.make_targets(obs, next_obs, reward if self.learn_reward else None)
        mean_all, _ = self(x, self.elite_idx)
        pred = self.target_normalizer.denormalize(mean_all.mean(dim=0))
        mse = (((pred - y) / self.target_normalizer.std) ** 2).mean().item()
        ss_res = ((pred - y) ** 2).sum(dim=0)
        ss_tot = ((y - y.mean(dim=0)) ** 2).sum(dim=0).clamp_min(1e-12)
        r2 = 1.0 - ss_res / ss_tot
        out = {"mse": mse, "r2_delta": r2[: self.delta_dim].mean().item()}
        if self.learn_reward:
            out["r2_reward"] = r2[self.delta_dim].item()
        if self.probabilistic:
            y_norm = self.target_normalizer.normalize(y)
            means, logvars, log_w = self.mixture_params(x, self.elite_idx)
            log_p = -self.target_dim * self._mixture_nll(means, logvars, log_w, y_norm)  # (n_elites, batch)
            log_p_ensemble = th.logsumexp(log_p, dim=0) - math.log(self.n_elites)
            # normalised -> target units: the density divides by prod(std), the NLL per dimension adds mean(log std)
            out["nll"] = (-log_p_ensemble.mean() / self.target_dim + self.target_normalizer.std.log().mean()).item()
            if self.n_components > 1:
                index = log_w.argmax(dim=-1)[..., None, None].expand(*log_w.shape[:2], 1, self.target_dim)
                modes = means.gather(2, index)[:, :, 0]  # (n_elites, batch, target_dim)
                out["mse_mode"] = ((modes - y_norm) ** 2).mean().item()
        return out

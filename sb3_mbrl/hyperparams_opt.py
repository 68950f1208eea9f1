"""
Optuna search spaces of sb3-mbrl's algorithms for rl-zoo3's ``--optimize`` (``sb3-mbrl train --optimize``).

rl-zoo3 keeps its samplers in ``rl_zoo3.hyperparams_opt``; these are sb3-mbrl's, added to rl-zoo3's
``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER`` tables by :func:`sb3_mbrl.zoo_registry.register`.
Each algorithm has a sampler (``sample_<algo>_params``, rl-zoo3's sampler signature) and a converter
(``convert_<algo>_params``: the values Optuna stores in ``trial.params`` to constructor arguments, which rl-zoo3
also calls on a stored trial for ``--trial-id``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

#: Policy network architectures the samplers choose from, by name (the names are what Optuna stores)
NET_ARCHS = {"small": [64, 64], "medium": [256, 256], "big": [400, 300]}
#: Dynamics model architectures (``model_kwargs["hidden_sizes"]``) the samplers choose from, by name
MODEL_ARCHS = {"small": [64, 64], "medium": [200, 200, 200], "big": [200, 200, 200, 200], "wide": [500, 500, 500]}

#: Hyperparameters set by the user with ``--hyperparams`` for this process: the samplers leave them alone
#: (filled by ``sb3-mbrl train --optimize``, see :func:`sb3_mbrl.zoo.train`)
PINNED_HYPERPARAMS: set[str] = set()

# A search space is a sequence of (Optuna name, hyperparameters it sets, suggest(trial, values so far) -> value or
# None to skip). The sampler suggests the raw values (what Optuna stores in ``trial.params``) and returns them
# converted to constructor arguments by the algorithm's converter; rl-zoo3 calls the same converter on a stored
# trial's params for ``--trial-id`` (``HYPERPARAMS_CONVERTER``). Hyperparameters fixed on the command line with
# ``--hyperparams`` are not tuned (see :data:`PINNED_HYPERPARAMS`), and the budget-defining settings
# (``learning_starts``, ``epoch_length``, ``n_timesteps``) stay those of the YAML entry.
SearchSpace = Sequence[tuple[str, tuple[str, ...], Callable[[Any, dict[str, Any]], Any]]]


def _elites(n_members: int) -> int:
    """MBPO's 5 elites of 7 members, kept in proportion for other ensemble sizes."""
    return max(1, round(n_members * 5 / 7))


def _convert_common(params: dict[str, Any]) -> dict[str, Any]:
    hyperparams = dict(params)
    if "one_minus_gamma" in hyperparams:
        hyperparams["gamma"] = 1.0 - hyperparams.pop("one_minus_gamma")
    if "batch_size_pow" in hyperparams:
        hyperparams["batch_size"] = 2 ** hyperparams.pop("batch_size_pow")
    if "net_arch" in hyperparams:
        hyperparams["policy_kwargs"] = dict(net_arch=list(NET_ARCHS[hyperparams.pop("net_arch")]))
    # model settings go to model_kwargs / model_fit_kwargs (a sampled dict replaces the YAML entry's, as rl-zoo3 does
    # with policy_kwargs: the model's other settings are then the algorithm's defaults)
    model_kwargs: dict[str, Any] = {}
    if "model_arch" in hyperparams:
        model_kwargs["hidden_sizes"] = list(MODEL_ARCHS[hyperparams.pop("model_arch")])
    if "n_members" in hyperparams:
        model_kwargs["n_members"] = hyperparams.pop("n_members")
        model_kwargs["n_elites"] = _elites(model_kwargs["n_members"])
    if model_kwargs:
        hyperparams["model_kwargs"] = model_kwargs
    if "model_max_epochs" in hyperparams:
        hyperparams["model_fit_kwargs"] = dict(max_epochs=hyperparams.pop("model_max_epochs"))
    if "rollout_length" in hyperparams:
        # a constant rollout length k: the schedule [epoch_min, epoch_max, k_min, k_max] with k_min = k_max = k
        k = int(hyperparams.pop("rollout_length"))
        hyperparams["rollout_schedule"] = [0, 0, k, k]
    return hyperparams


def _sample(
    space: SearchSpace, trial: Any, converter: Callable[[dict[str, Any]], dict[str, Any]]
) -> dict[str, Any]:
    raw: dict[str, Any] = {}
    for name, targets, suggest in space:
        if PINNED_HYPERPARAMS.intersection(targets):
            continue
        value = suggest(trial, raw)
        if value is not None:
            raw[name] = value
    hyperparams = converter(raw)
    for key in ("gamma", "batch_size"):
        if key in hyperparams:
            trial.set_user_attr(key, hyperparams[key])
    return hyperparams


def _categorical(name: str, choices: list) -> Callable[[Any, dict[str, Any]], Any]:
    return lambda trial, _: trial.suggest_categorical(name, choices)


def _float(name: str, low: float, high: float, log: bool = False) -> Callable[[Any, dict[str, Any]], Any]:
    return lambda trial, _: trial.suggest_float(name, low, high, log=log)


def _int(name: str, low: int, high: int, log: bool = False) -> Callable[[Any, dict[str, Any]], Any]:
    return lambda trial, _: trial.suggest_int(name, low, high, log=log)


#: MBPO: SAC's hyperparameters (discount, learning rate, batch size, Polyak coefficient, network size) and the
#: model-based ones: SAC updates per env step, real/imagined mix, rollout length, rollouts per step, model refit
#: period and model size.
MBPO_SPACE: SearchSpace = (
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 1e-3, 0.05, log=True)),
    ("learning_rate", ("learning_rate",), _float("learning_rate", 1e-4, 3e-3, log=True)),
    ("batch_size_pow", ("batch_size",), _int("batch_size_pow", 7, 9)),
    ("tau", ("tau",), _float("tau", 1e-3, 0.02, log=True)),
    ("net_arch", ("policy_kwargs",), _categorical("net_arch", list(NET_ARCHS))),
    ("gradient_steps", ("gradient_steps",), _categorical("gradient_steps", [1, 5, 10, 20])),
    ("real_ratio", ("real_ratio",), _float("real_ratio", 0.05, 0.5, log=True)),
    ("rollout_length", ("rollout_schedule",), _categorical("rollout_length", [1, 2, 5, 10, 15])),
    ("rollouts_per_step", ("rollouts_per_step",), _categorical("rollouts_per_step", [50, 100, 200, 400])),
    ("model_train_freq", ("model_train_freq",), _categorical("model_train_freq", [100, 250, 500])),
    ("model_arch", ("model_kwargs",), _categorical("model_arch", ["small", "medium", "big"])),
)


def convert_mbpo_params(params: dict[str, Any]) -> dict[str, Any]:
    """
    Optuna params of :func:`sample_mbpo_params` to MBPO arguments.

    :param params: the raw values (``trial.params``)
    :return: constructor arguments
    """
    return _convert_common(params)


def sample_mbpo_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for MBPO (:data:`MBPO_SPACE`), with rl-zoo3's sampler signature.

    :param trial: the Optuna trial
    :param n_actions: number of actions of the env (unused)
    :param n_envs: number of parallel envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: constructor arguments
    """
    return _sample(MBPO_SPACE, trial, convert_mbpo_params)


def _subsample_steps(trial: Any, raw: dict[str, Any]) -> int | None:
    if "train_freq" not in raw:
        return None
    return trial.suggest_int("subsample_steps", 1, min(raw["train_freq"], 8))


#: DynaDQN: DQN's hyperparameters plus the model's (ensemble, size, refit period, imagination).
DYNA_DQN_SPACE: SearchSpace = (
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 1e-4, 0.03, log=True)),
    ("learning_rate", ("learning_rate",), _float("learning_rate", 1e-4, 3e-3, log=True)),
    ("batch_size_pow", ("batch_size",), _int("batch_size_pow", 5, 8)),
    ("train_freq", ("train_freq",), _int("train_freq", 1, 256, log=True)),
    ("subsample_steps", ("gradient_steps",), _subsample_steps),
    ("exploration_fraction", ("exploration_fraction",), _float("exploration_fraction", 0.05, 0.5)),
    ("exploration_final_eps", ("exploration_final_eps",), _float("exploration_final_eps", 0.0, 0.2)),
    ("target_update_interval", ("target_update_interval",), _int("target_update_interval", 1, 1000, log=True)),
    ("net_arch", ("policy_kwargs",), _categorical("net_arch", list(NET_ARCHS))),
    ("n_members", ("model_kwargs",), _categorical("n_members", [3, 5, 7])),
    ("model_arch", ("model_kwargs",), _categorical("model_arch", ["small", "medium"])),
    ("model_train_freq", ("model_train_freq",), _categorical("model_train_freq", [64, 128, 256, 512])),
    ("rollouts_per_step", ("rollouts_per_step",), _categorical("rollouts_per_step", [5, 10, 20, 50])),
    ("real_ratio", ("real_ratio",), _float("real_ratio", 0.1, 0.9)),
    ("rollout_length", ("rollout_schedule",), _categorical("rollout_length", [1, 2, 3, 5])),
)


def convert_dyna_dqn_params(params: dict[str, Any]) -> dict[str, Any]:
    """
    Optuna params of :func:`sample_dyna_dqn_params` to DynaDQN arguments.

    :param params: the raw values (``trial.params``)
    :return: constructor arguments
    """
    hyperparams = _convert_common(params)
    if "subsample_steps" in hyperparams:
        # as rl-zoo3's DQN sampler: a gradient-step-to-data ratio of 1 / subsample_steps
        hyperparams["gradient_steps"] = max(hyperparams["train_freq"] // hyperparams.pop("subsample_steps"), 1)
    return hyperparams


def sample_dyna_dqn_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for DynaDQN (:data:`DYNA_DQN_SPACE`), with rl-zoo3's sampler signature.

    :param trial: the Optuna trial
    :param n_actions: number of actions of the env (unused)
    :param n_envs: number of parallel envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: constructor arguments
    """
    return _sample(DYNA_DQN_SPACE, trial, convert_dyna_dqn_params)


#: PETS: planner, planning horizon, particles, propagation, population and iterations (planner_kwargs common to
#: CEM, iCEM and MPPI), model size and fit length.
PETS_SPACE: SearchSpace = (
    ("planner", ("planner",), _categorical("planner", ["cem", "icem", "mppi"])),
    ("horizon", ("horizon",), _categorical("horizon", [10, 15, 20, 25, 30])),
    ("n_particles", ("n_particles",), _categorical("n_particles", [10, 20, 30])),
    ("propagation", ("propagation",), _categorical("propagation", ["fixed", "random"])),
    ("population_size", ("planner_kwargs",), _categorical("population_size", [100, 200, 400, 500])),
    ("iterations", ("planner_kwargs",), _int("iterations", 2, 6)),
    ("n_members", ("model_kwargs",), _categorical("n_members", [5, 7])),
    ("model_arch", ("model_kwargs",), _categorical("model_arch", ["medium", "big", "wide"])),
    ("model_max_epochs", ("model_fit_kwargs",), _categorical("model_max_epochs", [5, 10, 25, 50])),
)


#: PETS with ``planner="mcts"`` (Discrete actions): the search's simulations, rollout depth and rollouts per leaf,
#: its discount, and the model. Used instead of :data:`PETS_SPACE` when the YAML entry (or ``--hyperparams``) plans
#: with ``mcts`` (:data:`TREE_SEARCH`).
PETS_MCTS_SPACE: SearchSpace = (
    ("n_simulations", ("planner_kwargs",), _categorical("n_simulations", [8, 16, 32, 64])),
    ("rollout_depth", ("planner_kwargs",), _categorical("rollout_depth", [5, 10, 20])),
    ("n_rollouts", ("planner_kwargs",), _categorical("n_rollouts", [1, 2, 4])),
    ("search_gamma", ("planner_kwargs",), _categorical("search_gamma", [0.9, 0.97, 0.99, 1.0])),
    ("n_members", ("model_kwargs",), _categorical("n_members", [3, 5])),
    ("model_arch", ("model_kwargs",), _categorical("model_arch", ["small", "medium"])),
    ("model_max_epochs", ("model_fit_kwargs",), _categorical("model_max_epochs", [10, 25, 50])),
)

#: Set by ``sb3-mbrl train --optimize`` when the PETS entry plans with ``planner: mcts``: the sampler then draws
#: :data:`PETS_MCTS_SPACE` (a trajectory planner cannot act in a Discrete action space).
TREE_SEARCH: set[str] = set()


def convert_pets_params(params: dict[str, Any]) -> dict[str, Any]:
    """
    Optuna params of :func:`sample_pets_params` to PETS arguments.

    :param params: the raw values (``trial.params``)
    :return: constructor arguments
    """
    hyperparams = _convert_common(params)
    tree: dict[str, Any] = {
        key: hyperparams.pop(key) for key in ("n_simulations", "rollout_depth", "n_rollouts") if key in hyperparams
    }
    if not tree:
        # the trajectory planners keep the model's default elites (5, valid for every size PETS_SPACE samples); the
        # tree search samples smaller ensembles and keeps the derived elites (5 of 7 in proportion)
        hyperparams.get("model_kwargs", {}).pop("n_elites", None)
    planner_kwargs: dict[str, Any] = {
        key: hyperparams.pop(key) for key in ("population_size", "iterations") if key in hyperparams
    }
    if "search_gamma" in hyperparams:
        tree["gamma"] = hyperparams.pop("search_gamma")
    if tree:
        hyperparams["planner"] = "mcts"
        planner_kwargs.update(tree)
    if planner_kwargs:
        hyperparams["planner_kwargs"] = planner_kwargs
    return hyperparams


def sample_pets_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for PETS (:data:`PETS_SPACE`; :data:`PETS_MCTS_SPACE` when the entry plans with ``mcts``), with
    rl-zoo3's sampler signature.

    :param trial: the Optuna trial
    :param n_actions: number of actions of the env (unused)
    :param n_envs: number of parallel envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: constructor arguments
    """
    return _sample(PETS_MCTS_SPACE if "pets" in TREE_SEARCH else PETS_SPACE, trial, convert_pets_params)


def _kappa(trial: Any, raw: dict[str, Any]) -> float | None:
    # Dyna-Q+'s bonus applies to uniform planning only
    if raw.get("planning_mode", "uniform") != "uniform":
        return None
    return trial.suggest_categorical("kappa", [0.0, 1e-4, 1e-3, 1e-2])


def _planning_mode(trial: Any, raw: dict[str, Any]) -> str | None:
    # prioritized sweeping makes all its updates in the sweep, so it needs planning steps; without planning (Q-learning)
    # the mode is moot
    if raw.get("n_planning_steps", 1) == 0:
        return None
    return trial.suggest_categorical("planning_mode", ["uniform", "prioritized"])


def _theta(trial: Any, raw: dict[str, Any]) -> float | None:
    if raw.get("planning_mode") != "prioritized":
        return None
    return trial.suggest_float("theta", 1e-6, 1e-2, log=True)


#: DynaQ: step size, discount, (fixed) epsilon, planning steps and mode, Dyna-Q+ bonus, sweeping threshold, model.
DYNA_Q_SPACE: SearchSpace = (
    ("learning_rate", ("learning_rate",), _float("learning_rate", 0.01, 1.0, log=True)),
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 1e-3, 0.1, log=True)),
    ("epsilon", ("exploration_initial_eps", "exploration_final_eps"), _float("epsilon", 0.01, 0.3, log=True)),
    ("n_planning_steps", ("n_planning_steps",), _categorical("n_planning_steps", [0, 5, 10, 50, 100])),
    ("planning_mode", ("planning_mode",), _planning_mode),
    ("kappa", ("kappa",), _kappa),
    ("theta", ("theta",), _theta),
    ("model_type", ("model_type",), _categorical("model_type", ["deterministic", "stochastic"])),
)


def convert_dyna_q_params(params: dict[str, Any]) -> dict[str, Any]:
    """
    Optuna params of :func:`sample_dyna_q_params` to DynaQ arguments.

    :param params: the raw values (``trial.params``)
    :return: constructor arguments
    """
    hyperparams = _convert_common(params)
    if "epsilon" in hyperparams:
        # a fixed epsilon, as in Sutton & Barto's Dyna-Q
        epsilon = hyperparams.pop("epsilon")
        hyperparams["exploration_initial_eps"] = hyperparams["exploration_final_eps"] = epsilon
    return hyperparams


def sample_dyna_q_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for DynaQ (:data:`DYNA_Q_SPACE`), with rl-zoo3's sampler signature.

    :param trial: the Optuna trial
    :param n_actions: number of actions of the env (unused)
    :param n_envs: number of parallel envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: constructor arguments
    """
    return _sample(DYNA_Q_SPACE, trial, convert_dyna_q_params)




#: Dreamer: the discount, the world model's learning rate, updates per env step (``train_freq``), the sequence
#: length, the imagination horizon, the entropy bonus and the network size.
DREAMER_SPACE: SearchSpace = (
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 1e-3, 0.05, log=True)),
    ("learning_rate", ("learning_rate",), _float("learning_rate", 1e-4, 3e-3, log=True)),
    ("train_freq", ("train_freq",), _categorical("train_freq", [1, 2, 5, 10])),
    ("sequence_length", ("sequence_length",), _categorical("sequence_length", [16, 32, 64])),
    ("imagination_horizon", ("imagination_horizon",), _categorical("imagination_horizon", [5, 10, 15])),
    ("ent_coef", ("ent_coef",), _float("ent_coef", 1e-4, 1e-2, log=True)),
    ("net_arch", ("policy_kwargs",), _categorical("net_arch", list(NET_ARCHS))),
)


def convert_dreamer_params(params: dict[str, Any]) -> dict[str, Any]:
    """
    Optuna params of :func:`sample_dreamer_params` to Dreamer arguments.

    :param params: the raw values (``trial.params``)
    :return: constructor arguments
    """
    return _convert_common(params)


def sample_dreamer_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for Dreamer (:data:`DREAMER_SPACE`), with rl-zoo3's sampler signature.

    :param trial: the Optuna trial
    :param n_actions: number of actions of the env (unused)
    :param n_envs: number of parallel envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: constructor arguments
    """
    return _sample(DREAMER_SPACE, trial, convert_dreamer_params)


#: The three MLPs of MuZeroPolicy (``policy_kwargs["net_arch"]``) MuZero's sampler chooses from, by name: smaller
#: than :data:`NET_ARCHS` (the lock is solved with ``[32]``, and every simulation of every step runs them)
MUZERO_NET_ARCHS = {"tiny": [32], "small": [64, 64], "medium": [128, 128]}

#: MuZero: the discount, the learning rate, the batch size, gradient steps per env step, the search's simulations and
#: PUCT constant, the root noise, the unroll length K, the n of the n-step value targets and the network sizes.
MUZERO_SPACE: SearchSpace = (
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 3e-3, 0.1, log=True)),
    ("learning_rate", ("learning_rate",), _float("learning_rate", 3e-4, 3e-2, log=True)),
    ("batch_size_pow", ("batch_size",), _int("batch_size_pow", 5, 8)),
    ("gradient_steps", ("gradient_steps",), _categorical("gradient_steps", [1, 2, 4])),
    ("n_simulations", ("n_simulations",), _categorical("n_simulations", [8, 16, 25, 50])),
    ("c_puct", ("c_puct",), _float("c_puct", 0.5, 2.5)),
    ("dirichlet_alpha", ("dirichlet_alpha",), _categorical("dirichlet_alpha", [0.1, 0.25, 0.5, 1.0])),
    ("n_unroll_steps", ("n_unroll_steps",), _categorical("n_unroll_steps", [3, 5, 8])),
    ("td_steps", ("td_steps",), _categorical("td_steps", [5, 10, 20, 50])),
    ("net_arch", ("policy_kwargs",), _categorical("net_arch", list(MUZERO_NET_ARCHS))),
    ("latent_dim", ("policy_kwargs",), _categorical("latent_dim", [8, 16, 32])),
)


def convert_muzero_params(params: dict[str, Any]) -> dict[str, Any]:
    """
    Optuna params of :func:`sample_muzero_params` to MuZero arguments.

    :param params: the raw values (``trial.params``)
    :return: constructor arguments
    """
    hyperparams = dict(params)
    policy_kwargs: dict[str, Any] = {}
    if "net_arch" in hyperparams:
        policy_kwargs["net_arch"] = list(MUZERO_NET_ARCHS[hyperparams.pop("net_arch")])
    if "latent_dim" in hyperparams:
        policy_kwargs["latent_dim"] = hyperparams.pop("latent_dim")
    hyperparams = _convert_common(hyperparams)
    if policy_kwargs:
        hyperparams["policy_kwargs"] = policy_kwargs
    return hyperparams


def sample_muzero_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for MuZero (:data:`MUZERO_SPACE`), with rl-zoo3's sampler signature.

    :param trial: the Optuna trial
    :param n_actions: number of actions of the env (unused)
    :param n_envs: number of parallel envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: constructor arguments
    """
    return _sample(MUZERO_SPACE, trial, convert_muzero_params)

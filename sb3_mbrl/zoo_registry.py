"""
sb3-mbrl's algorithms as rl-zoo3 sees them.

rl-zoo3 has no plugin hook: like sbx, :func:`register` adds sb3-mbrl's algorithms to its ``ALGOS`` table and
their Optuna samplers and converters (:mod:`sb3_mbrl.hyperparams_opt`) to its ``HYPERPARAMS_SAMPLER`` and
``HYPERPARAMS_CONVERTER`` tables. Adding an algorithm to the zoo is one :class:`ZooAlgorithm` line in
:data:`ZOO_ALGORITHMS` plus its YAML file in ``zoo_configs/``.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_mbrl.hyperparams_opt import (
    convert_dreamer_params,
    convert_dyna_dqn_params,
    convert_dyna_q_params,
    convert_mbpo_params,
    convert_muzero_params,
    convert_pets_params,
    sample_dreamer_params,
    sample_dyna_dqn_params,
    sample_dyna_q_params,
    sample_mbpo_params,
    sample_muzero_params,
    sample_pets_params,
)

#: The rl-zoo3 hyperparameter files of sb3-mbrl's algorithms, shipped in the package (``zoo_configs/<algo>.yml``)
CONFIG_DIR = Path(__file__).parent / "zoo_configs"


@dataclass(frozen=True)
class ZooAlgorithm:
    """
    One sb3-mbrl algorithm as rl-zoo3 sees it.

    :param name: rl-zoo3 name (``--algo``; also the log folder and ``zoo_configs/<name>.yml``)
    :param import_path: ``"module:Class"``
    :param sampler: Optuna sampler (rl-zoo3's ``HYPERPARAMS_SAMPLER`` signature)
    :param converter: Optuna params to constructor arguments (rl-zoo3's ``HYPERPARAMS_CONVERTER``)
    :param default_env: env trained when no ``--env`` is given
    :param baseline: the rl-zoo3 algorithm it is compared against in learning-curve plots
    """

    name: str
    import_path: str
    sampler: Callable[..., dict[str, Any]]
    converter: Callable[[dict[str, Any]], dict[str, Any]]
    default_env: str
    baseline: str | None = None

    @property
    def config(self) -> Path:
        """The algorithm's embedded rl-zoo3 hyperparameter file (``zoo_configs/<name>.yml``)."""
        return CONFIG_DIR / f"{self.name}.yml"

    def load(self) -> type | None:
        """The algorithm class, or None while it is not part of the installed package (not merged yet)."""
        module_name, _, class_name = self.import_path.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            # only the missing module itself means "not there yet"; a broken import inside it is a bug
            if err.name is None or not (module_name == err.name or module_name.startswith(err.name + ".")):
                raise
            return None
        return getattr(module, class_name, None)


#: Every sb3-mbrl algorithm of the zoo (adding one is one line here, plus its YAML file in ``zoo_configs/``)
ZOO_ALGORITHMS: tuple[ZooAlgorithm, ...] = (
    ZooAlgorithm("mbpo", "sb3_mbrl:MBPO", sample_mbpo_params, convert_mbpo_params, "Pendulum-v1", "sac"),
    ZooAlgorithm("pets", "sb3_mbrl:PETS", sample_pets_params, convert_pets_params, "Pendulum-v1", "sac"),
    ZooAlgorithm("dyna_dqn", "sb3_mbrl:DynaDQN", sample_dyna_dqn_params, convert_dyna_dqn_params, "CartPole-v1", "dqn"),
    ZooAlgorithm("dyna_q", "sb3_mbrl:DynaQ", sample_dyna_q_params, convert_dyna_q_params, "sb3_mbrl/DynaMaze-v0"),
    ZooAlgorithm("dreamer", "sb3_mbrl:Dreamer", sample_dreamer_params, convert_dreamer_params, "Pendulum-v1", "sac"),
    ZooAlgorithm(
        "muzero", "sb3_mbrl:MuZero", sample_muzero_params, convert_muzero_params, "sb3_mbrl/CombinationLock-v0", "dqn"
    ),
)
#: :data:`ZOO_ALGORITHMS` by rl-zoo3 name
ZOO_BY_NAME = {algo.name: algo for algo in ZOO_ALGORITHMS}


def register() -> dict[str, type]:
    """
    Add every available sb3-mbrl algorithm, its sampler and its converter to rl-zoo3's tables (idempotent).
    Algorithms whose class cannot be imported yet are skipped.

    :return: the registered algorithms by rl-zoo3 name
    """
    from rl_zoo3 import hyperparams_opt as zoo_hyperparams_opt
    from rl_zoo3.utils import ALGOS

    registered = {}
    for algo in ZOO_ALGORITHMS:
        cls = algo.load()
        if cls is None:
            continue
        ALGOS[algo.name] = cls
        zoo_hyperparams_opt.HYPERPARAMS_SAMPLER[algo.name] = algo.sampler
        # older rl-zoo3 versions have no converter table (only needed for --trial-id)
        converters = getattr(zoo_hyperparams_opt, "HYPERPARAMS_CONVERTER", None)
        if converters is not None:
            converters[algo.name] = algo.converter
        registered[algo.name] = cls
    return registered


def available_algorithms() -> list[str]:
    """Names of the sb3-mbrl algorithms importable in this installation."""
    return [algo.name for algo in ZOO_ALGORITHMS if algo.load() is not None]


def load_zoo_agent(
    algo: str, env_id: str, folder: str = "logs", exp_id: int = 0, load_best: bool = False, seed: int = 0
) -> tuple[Any, Any, str]:
    """
    Load an agent saved by ``sb3-mbrl train`` and a one-env test env built as rl-zoo3's ``enjoy`` builds it (saved
    env wrappers, env kwargs and ``VecNormalize`` statistics), for ``sb3-mbrl plot model``.

    :param algo: rl-zoo3 name of the algorithm (sb3-mbrl's or rl-zoo3's own)
    :param env_id: the env id the agent was trained on
    :param folder: rl-zoo3 log folder (``-f`` of ``train``)
    :param exp_id: run id (0: the latest)
    :param load_best: load ``best_model.zip`` instead of the final model
    :param seed: seed of the test env
    :return: ``(agent, env, run folder)``
    """
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import ALGOS, create_test_env, get_model_path, get_saved_hyperparams

    register()
    env_name = EnvironmentName(env_id)
    _, model_path, log_path = get_model_path(exp_id, folder, algo, env_name, load_best)
    hyperparams, stats_path = get_saved_hyperparams(os.path.join(log_path, env_name), test_mode=True)
    env_kwargs = hyperparams.pop("env_kwargs", None) or {}
    env = create_test_env(
        env_name.gym_id, n_envs=1, stats_path=stats_path, seed=seed, should_render=False, hyperparams=hyperparams,
        env_kwargs=env_kwargs,
    )
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}
    agent = ALGOS[algo].load(model_path, device="cpu", custom_objects=custom_objects)
    return agent, env, log_path

"""
The hyperparameters of ``sb3_elue/zoo_configs/*.yml`` as constructor arguments, for Python code that runs them outside the zoo
(benchmarks, tests): one home for every hyperparameter set, the YAML, read the way the zoo reads it.

    from sb3_elue.hyperparams import zoo_entry
    hyperparams, env_kwargs = zoo_entry("elue", "sb3_elue/PointRotation-v0")
    model = ELUE("BeliefPolicy", make_meta_vec_env("sb3_elue/PointRotation-v0", **env_kwargs), **hyperparams)
"""

from pathlib import Path
from typing import Any

import yaml

# Package data, so an installed (not only an editable) package has them; a checkout's zoo_configs/ links here.
ZOO_CONFIGS = Path(__file__).resolve().parent / "zoo_configs"
# Keys the zoo consumes itself; the rest are the algorithm's constructor arguments.
ZOO_ONLY_KEYS = ("n_timesteps", "policy", "env_kwargs", "monitor_kwargs", "n_envs", "normalize", "env_wrapper", "callback")


def yaml_entry(path: str | Path, env_id: str) -> dict[str, Any]:
    """``env_id``'s entry (or ``default``) of the zoo YAML at ``path``, as written (``{}`` when it has neither)."""
    with open(path) as file:
        entries = yaml.safe_load(file)
    return dict(entries.get(env_id, entries.get("default", {})))


def zoo_entry(algo: str, env_id: str, config_dir: str | Path = ZOO_CONFIGS) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    Constructor arguments and ``env_kwargs`` of ``env_id``'s entry (or ``default``) in ``<config_dir>/<algo>.yml``.

    :param algo: the YAML's name ("elue", "pearl")
    :param env_id: the env id
    :param config_dir: the folder of the YAMLs (default: the package's ``sb3_elue/zoo_configs/``)
    :return: (hyperparameters without the zoo's own keys, env_kwargs); empty when the file does not exist
    """
    path = Path(config_dir) / f"{algo}.yml"
    if not path.exists():
        return {}, {}
    entry = yaml_entry(path, env_id)
    env_kwargs = dict(entry.get("env_kwargs") or {})
    hyperparams = {k: v for k, v in entry.items() if k not in ZOO_ONLY_KEYS}
    if isinstance(hyperparams.get("policy_kwargs"), str):
        hyperparams["policy_kwargs"] = eval(hyperparams["policy_kwargs"])  # as the zoo reads it: trusted files only
    return hyperparams, env_kwargs

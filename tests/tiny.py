"""The tiny models the tests build: seconds to train, same code paths as the defaults; and the env they train on."""

from dataclasses import dataclass
from typing import Any

from sb3_elue import ELUE, PEARL, make_meta_vec_env
from sb3_elue.common.meta_algorithm import MetaOffPolicyAlgorithm

ENV_ID = "sb3_elue/PointGoal-v0"

TINY = dict(
    learning_starts=60,
    batch_size=32,
    meta_batch_size=4,
    max_context=8,
    initial_embedding_steps=5,
    policy_kwargs=dict(net_arch=[32, 32], encoder_arch=dict(f=[32], g=[32]), decoder_arch=[32], representation_dim=8),
)
PEARL_TINY = dict(
    learning_starts=60,
    batch_size=32,
    meta_batch_size=4,
    context_size=8,
    context_buffer_size=50,
    policy_kwargs=dict(net_arch=[32, 32], encoder_arch=[32], latent_dim=3),
)


@dataclass(frozen=True)
class TinyAlgorithm:
    """A meta-RL algorithm of the package with its policy's name and its tiny settings."""

    cls: type[MetaOffPolicyAlgorithm]
    policy: str
    settings: dict[str, Any]

    @property
    def name(self) -> str:
        return self.cls.__name__

    def model(self, env: Any = None, n_envs: int = 1, seed: int = 0, **kwargs: Any) -> Any:
        """A tiny model (seed 0) on ``env``, by default PointGoal with ``n_envs`` envs; ``kwargs`` override settings."""
        env = env if env is not None else make_meta_vec_env(ENV_ID, n_envs=n_envs, seed=0)
        return self.cls(self.policy, env, seed=seed, **{**self.settings, **kwargs})


TINY_ELUE = TinyAlgorithm(ELUE, "BeliefPolicy", TINY)
TINY_PEARL = TinyAlgorithm(PEARL, "PEARLPolicy", PEARL_TINY)
# Every meta-RL algorithm of the package: the SB3 contract (tests/test_contract.py) and the misuse checks run on each.
ALGORITHMS = (TINY_ELUE, TINY_PEARL)

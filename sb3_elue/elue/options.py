"""The values ELUE's training-context and embedding options take, and the checks of its constructor's arguments."""

from types import MappingProxyType
from typing import Literal

import numpy as np
import torch as th

from sb3_elue.common.buffers import MultiTaskReplayBuffer
from sb3_elue.elue.embedding import EMBEDDING_REDUCTIONS, EMBEDDING_TARGETS

# How many transitions the training contexts hold (ELUE's context_sizes)
ContextSizes = Literal["uniform", "max"]
CONTEXT_SIZES = ("uniform", "max")
# Where one context comes from: uniform draws from the task's buffer, the start of one stored trial, or consecutive
# stored steps from anywhere in a trial
ContextSource = Literal["buffer", "trajectory", "window"]
CONTEXT_SOURCES = ("buffer", "trajectory", "window")
# The beliefs pi, Q and V train on (ELUE's rl_beliefs): those of contexts drawn as above, or the online belief each
# transition was collected under, or the one for half of a meta-batch's tasks and the other for the rest
RLBeliefs = Literal["context", "history", "mixed"]
RL_BELIEFS = ("context", "history", "mixed")
# The paper's belief training as ELUE arguments (the defaults are ours: docs/algorithm.md): the encoder and pi, Q and
# V on the beliefs of buffer draws, the decoders reconstructing the context itself
PAPER_BELIEF_TRAINING = MappingProxyType(
    {"rl_beliefs": "context", "embedding_context_source": None, "embedding_target": "context"}
)
# The buffer's sampler of each source: the first lengths[i] of n_per_task transitions of task i, as flat rows
_SAMPLER_OF_SOURCE = {
    "buffer": "sample_task_prefixes",
    "trajectory": "sample_trial_prefixes",
    "window": "sample_trial_windows",
}


def sample_contexts(
    buffer: MultiTaskReplayBuffer, source: ContextSource, tasks: np.ndarray, n_per_task: int, lengths: np.ndarray
) -> th.Tensor:
    """Flat context rows [sum(lengths), transition_dim], task i's ``lengths[i]`` drawn from ``source``."""
    return getattr(buffer, _SAMPLER_OF_SOURCE[source])(tasks, n_per_task, lengths).transitions()


def check_rl_beliefs(rl_beliefs: str) -> None:
    if rl_beliefs not in RL_BELIEFS:
        raise ValueError(
            f"rl_beliefs must be one of {RL_BELIEFS} (the beliefs of training contexts, the online belief each "
            f"transition was collected under, or half and half), got {rl_beliefs!r}."
        )


def check_context_arguments(context_sizes: str, context_source: str) -> None:
    if context_sizes not in CONTEXT_SIZES:
        raise ValueError(
            f"context_sizes must be one of {CONTEXT_SIZES} (k uniform in [1, max_context], or always max_context), "
            f"got {context_sizes!r}."
        )
    check_context_source(context_source)


def check_context_source(context_source: str) -> None:
    if context_source not in CONTEXT_SOURCES:
        raise ValueError(
            f"context_source must be one of {CONTEXT_SOURCES} (uniform draws from the task's buffer, the start of one "
            f"stored trial, consecutive steps from anywhere in one), got {context_source!r}."
        )


def check_embedding_arguments(
    max_context: int, embedding_reduction: str, embedding_target: str, embedding_train_freq: int
) -> None:
    if max_context < 1:
        raise ValueError(f"max_context must be >= 1 (transitions in a context), got {max_context}.")
    if embedding_reduction not in EMBEDDING_REDUCTIONS:
        raise ValueError(f"embedding_reduction must be one of {EMBEDDING_REDUCTIONS}, got {embedding_reduction!r}.")
    if embedding_target not in EMBEDDING_TARGETS:
        raise ValueError(f"embedding_target must be one of {EMBEDDING_TARGETS}, got {embedding_target!r}.")
    if embedding_train_freq < 1:
        raise ValueError(f"embedding_train_freq must be >= 1, got {embedding_train_freq}.")

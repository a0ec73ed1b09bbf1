"""
PEARL's meta-test modes (the ELUE paper's appendix): ``"pearlorg"``, PEARL's own protocol (the posterior updated
from every transition, z drawn from it at each episode start, no parameter update), and ``"pearlgrad"``, which also
fine-tunes pi, Q and V on the test task's data with the encoder frozen. Both run ``sb3_elue.elue.adaptation.adapt``'s
loop with the hooks below.
"""

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

from sb3_elue.common.buffers import MultiTaskReplayBuffer, TaskBatch
from sb3_elue.common.train_logs import TrainLogs
from sb3_elue.elue.adaptation import AdaptationHooks, AdaptationMode
from sb3_elue.pearl.encoder import sample_z

if TYPE_CHECKING:
    from sb3_elue.pearl.pearl import PEARL

PEARL_ADAPTATION_MODES: dict[str, AdaptationMode] = {
    mode.name: mode
    for mode in (
        AdaptationMode("pearlorg", "posterior updates and z drawn each episode, no gradient step (PEARLOrg)", False, False),
        AdaptationMode(
            "pearlgrad", "also fine-tune pi, Q and V on the task's data, the encoder frozen (PEARLGrad)", True, False
        ),
    )
}


def _any_model(model: "PEARL") -> None:
    """Every PEARL model can be adapted, an adapted one too: its networks keep their layout."""


def _start_fine_tuning(
    model: "PEARL", mode: AdaptationMode, learning_rate: float, obs: dict[str, np.ndarray], state: Any
) -> None:
    """End of the initial sampling: fresh optimizers for pi and for Q and V at the adaptation's learning rate."""
    if not mode.train_networks:
        return
    policy = model.policy
    for module in (model.actor, model.critic):
        module.optimizer = policy.optimizer_class(  # type: ignore[call-arg]
            module.parameters(), lr=learning_rate, **policy.optimizer_kwargs
        )


def gradient_step(model: "PEARL", buffer: MultiTaskReplayBuffer, task_id: int, batch_size: int, logs: TrainLogs) -> None:
    """
    One step of the SAC losses on the test task: meta-training's update with z ~ q(z | c), c a context of
    ``context_size`` transitions of the task's data, the encoder frozen (no gradient, no step).
    """
    batch = TaskBatch(*(x[0] for x in buffer.sample_tasks([task_id], batch_size)))
    with th.no_grad():
        context = buffer.sample_tasks([task_id], model.context_size).transitions()
        z = sample_z(*model.encoder.context_posterior(context))
    model.update_networks(batch, z.expand(batch_size, -1), None, logs)


PEARL_ADAPTATION_HOOKS = AdaptationHooks(_any_model, _start_fine_tuning, gradient_step)

"""What the policies of ELUE and PEARL share on top of SB3's BasePolicy: their optimizers and the training-mode switch."""

from collections.abc import Iterable

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn


class MetaPolicy(BasePolicy):
    """A BasePolicy whose parts each carry their own optimizer and whose training mode flips cheaply."""

    _all_modules: list[nn.Module] | None = None

    def make_optimizers(self, modules: Iterable[nn.Module], lr_schedule: Schedule) -> None:
        """
        ``module.optimizer`` for each module. Adam is the fused kernel unless the caller chose ``foreach``: the same
        step as the per-parameter loop, about twice as fast on the CPU (benchmarks/update_profile.py).
        """
        if self.optimizer_class is th.optim.Adam and "foreach" not in self.optimizer_kwargs:
            self.optimizer_kwargs.setdefault("fused", True)
        for module in modules:
            module.optimizer = self.optimizer_class(  # type: ignore[call-arg, assignment]
                module.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
            )

    def set_training_mode(self, mode: bool) -> None:
        # predict() and train() alternate every step; nn.Module.train's recursive walk and nn.Module.__setattr__
        # cost more than a small forward pass, so set the plain ``training`` attribute of a precomputed module list.
        if self._all_modules is None:
            self._all_modules = list(self.modules())
        for module in self._all_modules:
            object.__setattr__(module, "training", mode)

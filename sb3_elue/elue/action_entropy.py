"""pi2's action entropy beside the bottleneck (``action_ent_coef``) or in its place (``ent_coef``): SAC's alpha."""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule


class ActionEntropyMixin:
    """The temperature of pi2's action entropy, fixed or learned as SB3's SAC learns it; ELUE's attributes below."""

    ent_coef: float | str | None
    action_ent_coef: float | str | None
    target_entropy: float | str
    ent_coef_lr: float | None
    action_space: spaces.Space
    device: th.device
    lr_schedule: Schedule
    log_action_ent_coef: th.Tensor | None
    action_ent_coef_optimizer: th.optim.Adam | None
    target_action_entropy: float

    @property
    def _action_entropy_coef(self) -> float | str | None:
        """alpha of pi2's action entropy as set: action_ent_coef beside the bottleneck, or a learned ent_coef."""
        return self.ent_coef if isinstance(self.ent_coef, str) else self.action_ent_coef

    def _setup_action_entropy(self) -> None:
        self.log_action_ent_coef = None
        self.action_ent_coef_optimizer = None
        self.target_action_entropy = 0.0
        if self.ent_coef_lr is not None and not self.ent_coef_lr > 0:
            raise ValueError(f"ent_coef_lr must be a positive float or None (the learning rate), got {self.ent_coef_lr!r}.")
        if isinstance(self.target_entropy, str) and self.target_entropy != "auto":
            raise ValueError(f"target_entropy must be 'auto' or a float, got {self.target_entropy!r}.")
        if self.action_ent_coef is not None and self.ent_coef is not None:
            raise ValueError(
                "ent_coef (SAC's entropy instead of the bottleneck) and action_ent_coef (SAC's entropy beside it) "
                "cannot both be set: pick one."
            )
        coef = self._action_entropy_coef
        if coef is None:
            return
        if isinstance(coef, str):
            if not coef.startswith("auto"):
                name = "ent_coef" if isinstance(self.ent_coef, str) else "action_ent_coef"
                raise ValueError(f"{name} must be None, a float, 'auto' or 'auto_<initial value>', got {coef!r}.")
            initial = float(coef.split("_")[1]) if "_" in coef else 1.0
            self.target_action_entropy = self._resolved_target_entropy()
            self.log_action_ent_coef = th.log(th.full((1,), initial, device=self.device)).requires_grad_(True)
            lr = self.lr_schedule(1) if self.ent_coef_lr is None else self.ent_coef_lr
            self.action_ent_coef_optimizer = th.optim.Adam([self.log_action_ent_coef], lr=lr)
        elif float(coef) < 0:
            raise ValueError(f"action_ent_coef must be >= 0, got {coef}.")

    def _resolved_target_entropy(self) -> float:
        """SAC's target entropy of pi2's actions: ``"auto"`` is -dim(action space), as in SB3's SAC."""
        if self.target_entropy == "auto":
            return -float(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        return float(self.target_entropy)

    def _action_entropy_weight(self, log_prob_a: th.Tensor) -> th.Tensor | float:
        """alpha of pi2's action entropy (0 without it); learned ("auto"): one step of SB3's temperature loss first."""
        if self._action_entropy_coef is None:
            return 0.0
        if self.log_action_ent_coef is None or self.action_ent_coef_optimizer is None:
            return float(self._action_entropy_coef)
        loss = -(self.log_action_ent_coef * (log_prob_a.detach() + self.target_action_entropy)).mean()
        self.action_ent_coef_optimizer.zero_grad()
        loss.backward()
        self.action_ent_coef_optimizer.step()
        return self.log_action_ent_coef.detach().exp()

    def _action_entropy_save_params(self, state_dicts: list[str], tensors: list[str]) -> tuple[list[str], list[str]]:
        """The learned temperature and its optimizer among what ``save`` writes, when there is one."""
        if self.action_ent_coef_optimizer is None:
            return state_dicts, tensors
        return [*state_dicts, "action_ent_coef_optimizer"], [*tensors, "log_action_ent_coef"]

    def _action_entropy_optimizers(self) -> list[Any]:
        """The temperature's optimizer where it follows the learning-rate schedule (``ent_coef_lr`` None)."""
        if self.action_ent_coef_optimizer is None or self.ent_coef_lr is not None:
            return []
        return [self.action_ent_coef_optimizer]

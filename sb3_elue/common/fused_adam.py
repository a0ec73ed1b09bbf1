"""Several fused Adam optimizers stepped as one fused kernel (the update's optimizer steps, ``_optimize``)."""

import torch as th
from torch.optim.adam import adam as functional_adam

# The hyperparameters of an Adam group that fused_adam_step needs equal across groups, and the values it handles
ADAM_SHARED_KEYS = ("lr", "betas", "eps", "weight_decay")
ADAM_REQUIRED = {"fused": True, "amsgrad": False, "maximize": False, "capturable": False, "differentiable": False}


def fused_adam_step(optimizers: list[th.optim.Optimizer]) -> bool:
    """
    The step of several fused Adam optimizers as ONE fused kernel over all their parameters (the same per-element
    update as each optimizer's own step: Adam's state is per parameter), which saves each optimizer's Python
    overhead (about 0.25 ms a step on the CPU) and, on a GPU, kernel launches. Returns False, having done nothing,
    unless every optimizer is a ``torch.optim.Adam`` with ``fused=True``, float learning rates and the same
    hyperparameters in every group, and no step hooks, and every parameter with a gradient already has its state
    (the first step goes through ``Optimizer.step``, which creates it).
    """
    params, grads, exp_avgs, exp_avg_sqs, steps = [], [], [], [], []
    first = optimizers[0].param_groups[0]
    for optimizer in optimizers:
        if type(optimizer) is not th.optim.Adam or getattr(optimizer, "grad_scale", None) is not None:
            return False
        if getattr(optimizer, "_optimizer_step_pre_hooks", None) or getattr(optimizer, "_optimizer_step_post_hooks", None):
            return False  # hooks run around Optimizer.step, which this bypasses
        for group in optimizer.param_groups:
            if any(group.get(key) != value for key, value in ADAM_REQUIRED.items()) or group.get("decoupled_weight_decay"):
                return False
            if isinstance(group["lr"], th.Tensor) or any(group[key] != first[key] for key in ADAM_SHARED_KEYS):
                return False
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = optimizer.state.get(p)
                if not state:
                    return False
                params.append(p)
                grads.append(p.grad)
                exp_avgs.append(state["exp_avg"])
                exp_avg_sqs.append(state["exp_avg_sq"])
                steps.append(state["step"])
    beta1, beta2 = first["betas"]
    with th.no_grad():
        functional_adam(
            params,
            grads,
            exp_avgs,
            exp_avg_sqs,
            [],
            steps,
            fused=True,
            amsgrad=False,
            beta1=beta1,
            beta2=beta2,
            lr=first["lr"],
            weight_decay=first["weight_decay"],
            eps=first["eps"],
            maximize=False,
        )
    return True

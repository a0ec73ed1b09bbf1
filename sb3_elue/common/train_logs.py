"""Training diagnostics kept as tensors during the updates and read back once: no device sync per gradient step."""

from collections import defaultdict

import torch as th

TrainLogs = defaultdict[str, list[th.Tensor]]


def new_train_logs() -> TrainLogs:
    """An empty log: each update appends detached scalar tensors under its keys."""
    return defaultdict(list)


def mean_train_logs(logs: TrainLogs) -> dict[str, float]:
    """The mean of each key's values, with one host-device transfer for all of them."""
    if not logs:
        return {}
    means = th.stack([th.stack(values).float().mean() for values in logs.values()]).tolist()
    return dict(zip(logs, means, strict=True))

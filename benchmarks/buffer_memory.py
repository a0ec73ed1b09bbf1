"""
Memory and time of a MultiTaskReplayBuffer that meets many tasks with little data each (PointGoal's zoo entry: 200
train goals, buffer_size 10^6 per task ring, 2-dim states and actions), as collection fills it: rows stored one
add() at a time, each task's rows in a run, as trials store them.

    python benchmarks/buffer_memory.py  # defaults: 200 tasks x 15 rows, capacity 10^6, obs 2, action 2
    python benchmarks/buffer_memory.py --n-tasks 45 --rows-per-task 300 --obs-dim 39 --action-dim 4  # ML45-like
"""

import argparse
import time

import numpy as np
from gymnasium import spaces

from sb3_elue.common.buffers import MultiTaskReplayBuffer


def resident_bytes() -> int:
    """This process's resident set size (Linux's /proc; psutil is not a dependency)."""
    for line in open("/proc/self/status", encoding="ascii"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status: this benchmark reads Linux's /proc")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-tasks", type=int, default=200)
    parser.add_argument("--rows-per-task", type=int, default=15)
    parser.add_argument("--capacity", type=int, default=10**6, help="buffer_size: each task ring's capacity")
    parser.add_argument("--obs-dim", type=int, default=2)
    parser.add_argument("--action-dim", type=int, default=2)
    args = parser.parse_args()

    obs_space = spaces.Box(-np.inf, np.inf, (args.obs_dim,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (args.action_dim,), np.float32)
    buffer = MultiTaskReplayBuffer(args.capacity, obs_space, action_space, device="cpu")
    rng = np.random.default_rng(0)
    rss_before = resident_bytes()
    start = time.process_time()
    for task in range(args.n_tasks):
        for _ in range(args.rows_per_task):
            obs = rng.standard_normal((1, args.obs_dim), dtype=np.float32)
            action = rng.uniform(-1, 1, (1, args.action_dim))
            buffer.add(obs, obs, action, np.zeros(1), np.zeros(1), [{"task_id": task, "TimeLimit.truncated": False}])
    seconds = time.process_time() - start
    rss_growth = resident_bytes() - rss_before
    stored_bytes = buffer.size() * buffer._row_bytes
    print(
        f"{args.n_tasks} tasks x {args.rows_per_task} rows, capacity {args.capacity}, obs {args.obs_dim}, "
        f"action {args.action_dim}: {buffer.size()} rows ({stored_bytes / 1e6:.2f} MB of data)"
    )
    print(f"fill: {seconds:.2f} s CPU ({seconds / buffer.size() * 1e3:.3f} ms per add)")
    print(f"resident memory grown by {rss_growth / 1e6:.1f} MB")


if __name__ == "__main__":
    main()

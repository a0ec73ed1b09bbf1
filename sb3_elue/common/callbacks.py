"""MetaEvalCallback: the paper's meta-test axes (first- and third-episode returns on held-out tasks) during training."""

import csv
import os
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import GymEnv

from sb3_elue.common.evaluation import MetaEvaluation, evaluate_meta, single_env, warn_if_train_split
from sb3_elue.envs.vec_env import unwrap_meta_env

# The episodes of a trial that get their own keys: the paper's figures plot the first and the third.
NAMED_EPISODES = {0: "first", 1: "second", 2: "third"}


class MetaEvalCallback(BaseCallback):
    """
    Every ``eval_freq`` environment steps, run :func:`evaluate_meta` (one trial of ``episodes_per_task`` episodes
    per held-out task, the belief carried across the trial) and record under ``eval/``:
    ``first_episode_return``, ``first_episode_return_std``, ``first_episode_success`` and the same for the second
    and third episodes (when the trial has them), and ``mean_return`` over all episodes. The model with the best
    first-episode return is saved as ``best_model.zip``; with ``log_path`` each evaluation is also appended to
    ``meta_eval.csv`` (the same keys, plus ``time/total_timesteps``), which ``sb3_elue.plots`` reads.

    :param eval_env: a MetaTaskEnv of held-out tasks (``split="test"``), possibly wrapped, or a DummyVecEnv of one
    :param eval_freq: evaluate every this many environment steps (all training envs together)
    :param n_tasks: tasks per evaluation (default: every task of the split)
    :param episodes_per_task: episodes per trial (3 for the paper's third-episode axis)
    :param deterministic: deterministic actions
    :param best_model_save_path: folder for ``best_model.zip`` (None: not saved)
    :param log_path: folder for ``meta_eval.csv`` (None: not written)
    :param verbose: 1 prints each evaluation
    """

    def __init__(
        self,
        eval_env: GymEnv,
        eval_freq: int = 10_000,
        n_tasks: int | None = None,
        episodes_per_task: int = 3,
        deterministic: bool = True,
        best_model_save_path: str | None = None,
        log_path: str | None = None,
        verbose: int = 1,
    ):
        super().__init__(verbose=verbose)
        if eval_freq < 1:
            raise ValueError(f"eval_freq must be >= 1 (environment steps), got {eval_freq}.")
        if episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}.")
        self.eval_env = eval_env
        self.eval_freq = eval_freq
        self.n_tasks = n_tasks
        self.episodes_per_task = episodes_per_task
        self.deterministic = deterministic
        self.best_model_save_path = best_model_save_path
        self.log_path = log_path
        self.best_first_episode_return = -np.inf
        self.evaluations: list[tuple[int, MetaEvaluation]] = []
        self._next_eval = eval_freq

    def _init_callback(self) -> None:
        gym_env = single_env(self.eval_env)  # type: ignore[arg-type]
        warn_if_train_split(unwrap_meta_env(gym_env), "MetaEvalCallback")
        for folder in (self.best_model_save_path, self.log_path):
            if folder is not None:
                os.makedirs(folder, exist_ok=True)
        self._next_eval = (self.num_timesteps // self.eval_freq + 1) * self.eval_freq  # also when learning continues

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self._next_eval = (self.num_timesteps // self.eval_freq + 1) * self.eval_freq
            self.evaluate()
        return True

    def evaluate(self) -> dict[str, Any]:
        """Run one evaluation now, record it, save the best model; returns the recorded values."""
        evaluation = evaluate_meta(
            self.model, self.eval_env, self.n_tasks, self.episodes_per_task, deterministic=self.deterministic
        )
        self.evaluations.append((self.num_timesteps, evaluation))
        row: dict[str, Any] = {"time/total_timesteps": self.num_timesteps}
        for episode, name in NAMED_EPISODES.items():
            if episode < self.episodes_per_task:
                row[f"eval/{name}_episode_return"] = float(evaluation.mean[episode])
                row[f"eval/{name}_episode_return_std"] = float(evaluation.std[episode])
                row[f"eval/{name}_episode_success"] = float(evaluation.success_rate[episode])
        row["eval/mean_return"] = float(evaluation.returns.mean())
        for key, value in row.items():
            self.logger.record(key, value, exclude="tensorboard" if key.startswith("time/") else None)

        first = row["eval/first_episode_return"]
        if self.verbose >= 1:
            print(f"Meta-eval at {self.num_timesteps} steps: return per episode {np.round(evaluation.mean, 2).tolist()}")
        if first > self.best_first_episode_return:
            self.best_first_episode_return = first
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_model"))
                if self.verbose >= 1:
                    print(f"New best first-episode return {first:.2f}: saved best_model.zip")
        if self.log_path is not None:
            self._append_csv(row)
        self.logger.dump(self.num_timesteps)
        return row

    def _append_csv(self, row: dict[str, Any]) -> None:
        path = os.path.join(self.log_path, "meta_eval.csv")  # type: ignore[arg-type]
        new_file = not os.path.exists(path) or len(self.evaluations) == 1
        with open(path, "w" if new_file else "a", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=list(row))
            if new_file:
                writer.writeheader()
            writer.writerow(row)

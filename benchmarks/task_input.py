"""Is it the RL core or the belief? ELUE's networks and losses with the true task in place of the belief.

    python benchmarks/task_input.py --seeds 0 1 2 --steps 10000 --eval-every 2500

Three agents with the same RL core (ELUE's pi, Q and V with their bottlenecks, V target, reward scale, meta-batches;
the zoo's PointGoal entry, ``sb3_elue.demo.POINT_GOAL_HYPERPARAMS``), which differ only in what tells them the task:

- ``belief``: ELUE as it is, the online belief of its embedding;
- ``task_as_belief``: the task vector (the goal) in the belief's place, in training (each transition's own task)
  and in acting (the current task), through the same channel: into the trunk before the bottleneck, never into the
  head (``latent_dim=1``: a belief of 2 numbers, the goal's 2);
- ``task_in_state``: NoEmb (``use_embedding=False``) with the goal appended to the state, which bypasses the
  bottleneck to the head as the state does.

If the two task agents reach the Oracle's return and ELUE does not, the gap is in what the belief gives the policy,
not in the RL core or the bottleneck. Every agent is scored by the benchmarks' protocol (``meta_algorithms.py``'s
held-out tasks and seeded trials) every ``--eval-every`` steps; one JSON line per evaluation on stdout.
"""

import argparse
import json
import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from meta_algorithms import EPISODES_PER_TASK, EVAL_SEED

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.baselines.oracle import task_vector
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.common.task_batch import TaskBatch
from sb3_elue.demo import ENV_ID, POINT_GOAL_ENV_KWARGS, POINT_GOAL_HYPERPARAMS
from sb3_elue.elue.options import PAPER_BELIEF_TRAINING
from sb3_elue.elue.policies import BeliefPolicy
from sb3_elue.envs.meta_env import OBSERVATION_KEY, MetaTaskEnv
from sb3_elue.envs.vec_env import unwrap_meta_env

AGENTS = ("belief", "task_as_belief", "task_in_state")


class TaskInState(gym.ObservationWrapper):
    """A MetaTaskEnv's Dict observation with the task vector appended to its state."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.task = task_vector(unwrap_meta_env(env))
        spaces_ = dict(env.observation_space.spaces)  # type: ignore[attr-defined]
        state = spaces_[OBSERVATION_KEY]
        extra = np.full(self.task.dim, np.inf, dtype=np.float32)
        spaces_[OBSERVATION_KEY] = spaces.Box(np.concatenate([state.low, -extra]), np.concatenate([state.high, extra]))
        self.observation_space = spaces.Dict(spaces_)

    def observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        task = self.task.fn(unwrap_meta_env(self.env)).astype(np.float32)
        return {**observation, OBSERVATION_KEY: np.concatenate([observation[OBSERVATION_KEY], task])}


class TaskAsBeliefPolicy(BeliefPolicy):
    """BeliefPolicy that acts on the current task's vector where it would act on its belief."""

    task_source: MetaTaskEnv | None = None  # the env whose current task it acts on

    def task_input(self, obs: Any, state: Any, episode_start: Any, deterministic: bool) -> tuple[th.Tensor, Any]:
        assert self.task_source is not None, "set_task_source first"
        task = task_vector(self.task_source).fn(self.task_source)
        return th.as_tensor(task, dtype=th.float32).reshape(1, -1).repeat(obs[OBSERVATION_KEY].shape[0], 1), state


class TaskAsBeliefELUE(ELUE):
    """ELUE whose networks get the task vector where they get the belief (training and acting); the embedding idles."""

    policy: TaskAsBeliefPolicy

    def set_task_source(self, meta: MetaTaskEnv) -> None:
        """The env whose current task the policy acts on (the training env, or the eval env while scoring)."""
        self.policy.task_source = meta

    def _training_beliefs(self, tasks: np.ndarray, batch: TaskBatch) -> tuple[th.Tensor, th.Tensor]:
        meta = unwrap_meta_env(self.env.envs[0])  # type: ignore[union-attr]
        vector_of_id = dict(zip(meta.task_ids, meta.tasks, strict=True))
        vectors = th.as_tensor(np.stack([np.asarray(vector_of_id[int(t)], dtype=np.float32).reshape(-1) for t in tasks]))
        per_transition = vectors[:, None, :].expand(-1, batch.rewards.shape[1], -1)
        return per_transition, per_transition


def build(
    agent: str, seed: int, elue_kwargs: dict[str, Any] | None = None, env_kwargs: dict[str, Any] | None = None
) -> tuple[ELUE, Any, Any]:
    """
    The model, its training env and its eval env (held-out tasks); ``elue_kwargs`` override the belief agent's,
    ``env_kwargs`` go to both envs over the zoo entry's (e.g. ``num_train_tasks``: the held-out tasks are drawn after
    the train tasks, so another train split also draws other held-out goals).
    """
    hyperparams = dict(POINT_GOAL_HYPERPARAMS)
    env_kwargs = {**POINT_GOAL_ENV_KWARGS, **(env_kwargs or {})}
    if agent != "belief":  # the task agents have no encoder to train, nor online beliefs to train on
        hyperparams.update(PAPER_BELIEF_TRAINING)
    if agent == "task_in_state":

        def factory(**kwargs: Any) -> gym.Env:
            return TaskInState(gym.make(ENV_ID, **kwargs).unwrapped)

        env = make_meta_vec_env(factory, seed=seed, **env_kwargs)
        eval_env = make_meta_vec_env(factory, split="test", seed=0, **env_kwargs)
        return ELUE("BeliefPolicy", env, seed=seed, **hyperparams, use_embedding=False), env, eval_env
    env = make_meta_vec_env(ENV_ID, seed=seed, **env_kwargs)
    eval_env = make_meta_vec_env(ENV_ID, split="test", seed=0, **env_kwargs)
    if agent == "belief":
        return ELUE("BeliefPolicy", env, seed=seed, **{**hyperparams, **(elue_kwargs or {})}), env, eval_env
    task_dim = task_vector(unwrap_meta_env(env.envs[0])).dim
    if task_dim % 2:
        raise ValueError(f"task_as_belief needs an even task vector (a belief is 2 x latent_dim), got {task_dim}.")
    hyperparams["policy_kwargs"] = {**hyperparams["policy_kwargs"], "latent_dim": task_dim // 2}
    return TaskAsBeliefELUE(TaskAsBeliefPolicy, env, seed=seed, **hyperparams), env, eval_env


def run(
    agent: str,
    seed: int,
    steps: int,
    eval_every: int,
    eval_tasks: int,
    elue_kwargs: dict[str, Any],
    env_kwargs: dict[str, Any],
    save_dir: str | None = None,
) -> None:
    th.set_num_threads(1)
    model, env, eval_env = build(agent, seed, elue_kwargs, env_kwargs)
    while model.num_timesteps < steps:
        if isinstance(model, TaskAsBeliefELUE):
            model.set_task_source(unwrap_meta_env(env.envs[0]))
        model.learn(eval_every, reset_num_timesteps=False)
        if isinstance(model, TaskAsBeliefELUE):
            model.set_task_source(unwrap_meta_env(eval_env.envs[0]))
        scores = evaluate_meta(model, eval_env, eval_tasks, EPISODES_PER_TASK, seed=EVAL_SEED)
        point = {"agent": agent, "seed": seed, "steps": model.num_timesteps, "mean": scores.mean.round(3).tolist()}
        if agent == "belief" and elue_kwargs:
            point["elue_kwargs"] = elue_kwargs
        if env_kwargs:
            point["env_kwargs"] = env_kwargs
        print(json.dumps({**point, "success_rate": scores.success_rate.round(3).tolist()}), flush=True)
    if save_dir is not None:
        model.save(os.path.join(save_dir, f"{agent}_seed{seed}"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", nargs="+", choices=AGENTS, default=list(AGENTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-tasks", type=int, default=24)
    parser.add_argument("--elue-kwargs", type=json.loads, default={}, help="JSON dict of the belief agent's ELUE arguments")
    parser.add_argument(
        "--env-kwargs",
        type=json.loads,
        default={},
        help="JSON dict of the envs' arguments over the zoo entry's, e.g. {\"num_train_tasks\": 40}",
    )
    parser.add_argument("--save-models", default=None, help="folder for each run's final model, AGENT_seedS.zip")
    args = parser.parse_args()
    for agent in args.agents:
        for seed in args.seeds:
            run(agent, seed, args.steps, args.eval_every, args.eval_tasks, args.elue_kwargs, args.env_kwargs, args.save_models)


if __name__ == "__main__":
    main()

"""
The SB3 contract, written once and run for every meta-RL algorithm of the package (``tiny.ALGORITHMS``), as
sb3-contrib runs its tests over a list of model classes: learn on Dummy and Subproc VecEnvs, predict with a carried
state, save/load round trips (model and replay buffer), set_env, seeding, callbacks, SB3's evaluation, env checks,
and the options every algorithm shares (gradient clipping).
"""

from collections import Counter

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import SubprocVecEnv
from tiny import ENV_ID

from sb3_elue import make_meta_vec_env
from sb3_elue.envs import NEW_TASK_KEY, TRANSITION_KEY

SPACES_ERROR = r"(?s)another observation space.*model's observation space.*env's"


def parameters(model) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def optimizer_names(model) -> list[str]:
    """The optimizers the zip holds (``actor.optimizer``, ...), as the algorithm declares them."""
    return [name for name in model._get_torch_save_params()[0] if name.endswith("optimizer")]


def optimizer(model, name: str) -> th.optim.Optimizer:
    owner = model
    for part in name.split(".")[:-1]:
        owner = getattr(owner, part)
    return getattr(owner, name.split(".")[-1])


def context_observation(n_envs: int = 1) -> dict[str, np.ndarray]:
    """An observation whose transition holds something (not a new task), so that the state matters."""
    obs = make_meta_vec_env(ENV_ID, n_envs=n_envs, seed=3).reset()
    obs[TRANSITION_KEY][:] = 0.3
    obs[NEW_TASK_KEY][:] = 0.0
    return obs


class TaskCounter(BaseCallback):
    """The transitions of each task that learn() collects, and the tasks of each env, from the envs' infos."""

    def __init__(self):
        super().__init__()
        self.counts: Counter[int] = Counter()
        self.tasks_of_env: dict[int, set[int]] = {}

    def _on_step(self) -> bool:
        for env_index, info in enumerate(self.locals["infos"]):
            self.counts[int(info["task_id"])] += 1
            self.tasks_of_env.setdefault(env_index, set()).add(int(info["task_id"]))
        return True


# ---------------------------------------------------------------------------------------------------------- learn
@pytest.mark.parametrize("n_envs", [1, 3])
def test_learn_dummy_vec_env(algorithm, n_envs):
    model = algorithm.model(n_envs=n_envs)
    before = parameters(model).clone()
    model.learn(120)
    assert model.num_timesteps >= 120 and model._n_updates > 0
    assert model.replay_buffer.size() == model.num_timesteps
    assert not th.equal(before, parameters(model)), "training must change the parameters"


@pytest.mark.slow
def test_learn_subproc_vec_env(algorithm):
    """Every worker's transitions reach the buffer, each in its task's ring, and the model trains on them."""
    env = make_meta_vec_env(ENV_ID, n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        model = algorithm.model(env)
        counter = TaskCounter()
        before = parameters(model).clone()
        model.learn(100, callback=counter)
        assert model.num_timesteps == 100 and sum(counter.counts.values()) == 100
        buffer = model.replay_buffer
        assert {int(task): buffer.task_size(task) for task in buffer.task_ids()} == dict(counter.counts)
        assert len(counter.tasks_of_env) == 2 and all(counter.tasks_of_env.values()), "both workers collected"
        assert counter.tasks_of_env[0].isdisjoint(counter.tasks_of_env[1]), "each worker has its share of the tasks"
        assert model._n_updates > 0 and not th.equal(before, parameters(model)), "gradient steps were taken"
    finally:
        env.close()


def test_seed_fixes_the_run(algorithm):
    runs = []
    for seed in (0, 0, 1):
        model = algorithm.model(n_envs=2, seed=seed)
        model.learn(100)
        runs.append(model)
    first, second, other = runs
    assert th.equal(parameters(first), parameters(second))
    np.testing.assert_array_equal(first.replay_buffer.task_ids(), second.replay_buffer.task_ids())
    for task in first.replay_buffer.task_ids():
        ours, theirs = first.replay_buffer.task_transitions(task), second.replay_buffer.task_transitions(task)
        assert all(th.equal(mine, other) for mine, other in zip(ours, theirs, strict=True))
    assert not th.equal(parameters(first), parameters(other))


# -------------------------------------------------------------------------------------------------------- predict
def test_predict_single_and_batched_observation(algorithm):
    model = algorithm.model()
    env = gym.make(ENV_ID, split="test", seed=1)
    obs, _ = env.reset()
    action, state = model.predict(obs)
    assert action.shape == env.action_space.shape and env.action_space.contains(action.astype(np.float32))
    assert isinstance(state, tuple) and all(part.shape[0] == 1 for part in state)
    actions, states = model.predict(make_meta_vec_env(ENV_ID, n_envs=4, seed=0).reset(), deterministic=True)
    assert actions.shape == (4, 2) and all(part.shape[0] == 4 for part in states)


def test_predict_carries_the_state(algorithm):
    """The returned state changes what the next call does: the task variable is built from the transitions in it."""
    model = algorithm.model()
    obs, state = context_observation(), None
    for transition in np.random.default_rng(0).normal(size=(4, *obs[TRANSITION_KEY].shape)).astype(np.float32):
        obs[TRANSITION_KEY][:] = transition
        _, state = model.predict(obs, state=state, deterministic=True)
    carried, _ = model.predict(obs, state=state, episode_start=np.array([True]), deterministic=True)
    alone, _ = model.predict(obs, episode_start=np.array([True]), deterministic=True)
    assert not np.allclose(carried, alone)


def test_predict_needs_a_meta_observation(algorithm):
    with pytest.raises(ValueError, match="Dict observation of a MetaTaskEnv"):
        algorithm.model().predict(np.zeros(2, dtype=np.float32))


def test_sb3_evaluate_policy_carries_the_state(algorithm):
    model = algorithm.model()
    calls = []
    predict = model.predict

    def spy(observation, state=None, episode_start=None, deterministic=False):
        actions, new_state = predict(observation, state, episode_start, deterministic)
        calls.append((state, new_state))
        return actions, new_state

    model.predict = spy  # type: ignore[method-assign]
    mean_return, _ = evaluate_policy(model, make_meta_vec_env(ENV_ID, split="test", seed=1), n_eval_episodes=2)
    assert -50.0 < mean_return < 0.0  # 20 steps of -distance: at most 1 + 0.1 * sqrt(2) * t from a goal on the unit circle
    assert len(calls) == 40 and all(given is returned for (given, _), (_, returned) in zip(calls[1:], calls, strict=False))


# ------------------------------------------------------------------------------------------------ save and load
def test_save_load_same_actions_and_learning_continues(algorithm, tmp_path):
    model = algorithm.model()
    model.learn(100)
    obs = context_observation()
    _, state = model.predict(obs, deterministic=True)
    actions, next_state = model.predict(obs, state=state, episode_start=np.array([True]), deterministic=True)
    model.save(tmp_path / "model")

    loaded = algorithm.cls.load(tmp_path / "model", env=make_meta_vec_env(ENV_ID, n_envs=2, seed=0))
    assert loaded.n_envs == 2 and type(loaded.policy) is type(model.policy)
    loaded_actions, loaded_state = loaded.predict(obs, state=state, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_array_equal(loaded_actions, actions)
    for value, loaded_value in zip(next_state, loaded_state, strict=True):
        np.testing.assert_array_equal(value, loaded_value)
    for name in optimizer_names(model):
        original, restored = optimizer(model, name).state_dict(), optimizer(loaded, name).state_dict()
        assert original["state"].keys() == restored["state"].keys() and len(restored["state"]) > 0, name
    before = parameters(loaded).clone()
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 100
    assert not th.equal(before, parameters(loaded))


def test_replay_buffer_round_trip(algorithm, tmp_path):
    model = algorithm.model()
    model.learn(100)
    model.save_replay_buffer(tmp_path / "buffer")
    fresh = algorithm.model()
    fresh.load_replay_buffer(tmp_path / "buffer")
    assert type(fresh.replay_buffer) is type(model.replay_buffer)
    assert fresh.replay_buffer.size() == model.replay_buffer.size()
    for task in model.replay_buffer.task_ids():
        assert fresh.replay_buffer.task_size(task) == model.replay_buffer.task_size(task)


def test_set_env_continues_on_the_new_env(algorithm):
    model = algorithm.model()
    model.learn(70)
    model.set_env(make_meta_vec_env(ENV_ID, n_envs=1, seed=5))
    assert model._last_obs is None, "a new env starts with a reset"
    model.learn(30, reset_num_timesteps=False)
    assert model.num_timesteps == 100 and model.replay_buffer.size() == 100
    with pytest.raises(ValueError, match=SPACES_ERROR):
        model.set_env(make_meta_vec_env("sb3_elue/HalfCheetahVel-v0", seed=0))


def test_load_with_other_spaces_names_both(algorithm, tmp_path):
    algorithm.model().save(tmp_path / "model")
    with pytest.raises(ValueError, match=SPACES_ERROR):
        algorithm.cls.load(tmp_path / "model", env=make_meta_vec_env("sb3_elue/HalfCheetahVel-v0", seed=0))


# ---------------------------------------------------------------------------------------------------- callbacks
def test_callbacks_and_progress_bar(algorithm, tmp_path):
    eval_env = make_meta_vec_env(ENV_ID, split="test", n_envs=1, seed=1)
    callbacks = [
        EvalCallback(eval_env, eval_freq=50, n_eval_episodes=2, best_model_save_path=str(tmp_path), verbose=0),
        CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt"), name_prefix="model"),
    ]
    algorithm.model().learn(110, callback=callbacks, progress_bar=True)
    assert (tmp_path / "best_model.zip").exists()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir())[:1] == ["model_100_steps.zip"]


# --------------------------------------------------------------------------------------------------- env checks
def test_non_meta_env_and_bad_arguments_are_clear_errors(algorithm):
    with pytest.raises(ValueError, match="meta env"):
        algorithm.cls(algorithm.policy, "Pendulum-v1")
    with pytest.raises(ValueError, match="multiple of meta_batch_size"):
        algorithm.model(batch_size=30, meta_batch_size=4)
    with pytest.raises(TypeError, match=f"needs a {algorithm.cls.replay_buffer_base.__name__}"):
        algorithm.model(replay_buffer_class=dict)


def test_discrete_actions_are_rejected(algorithm):
    class DiscreteMeta(gym.Env):
        observation_space = gym.spaces.Dict(
            {k: gym.spaces.Box(-1, 1, (1,)) for k in ("observation", "transition", "new_task")}
        )
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(AssertionError, match="action spaces"):
        algorithm.cls(algorithm.policy, DiscreteMeta())


def test_the_callers_policy_kwargs_are_not_modified(algorithm):
    policy_kwargs = dict(algorithm.settings["policy_kwargs"])
    algorithm.model(policy_kwargs=policy_kwargs)
    assert policy_kwargs == algorithm.settings["policy_kwargs"]


def test_device_auto_picks_cuda_where_there_is_one(algorithm):
    model = algorithm.model(device="auto")
    expected = "cuda" if th.cuda.is_available() else "cpu"
    assert model.device.type == expected
    assert {p.device.type for p in model.policy.parameters()} == {expected}


# ------------------------------------------------------------------------------------------------ shared options
def test_max_grad_norm_clips_each_optimizers_gradient(algorithm):
    """After a gradient step the gradients an optimizer stepped with have at most max_grad_norm as global norm."""
    norms = {}
    for max_grad_norm in (None, 1e-3):
        model = algorithm.model(max_grad_norm=max_grad_norm)
        with pytest.warns(UserWarning, match="no gradient step"):
            model.learn(model.learning_starts)  # data only
        before = parameters(model).clone()
        model.train(gradient_steps=1, batch_size=model.batch_size)
        assert not th.equal(before, parameters(model)), "a clipped step still updates the networks"
        norms[max_grad_norm] = {
            name: float(th.linalg.vector_norm(th.stack([th.linalg.vector_norm(p.grad) for p in params])))
            for name in optimizer_names(model)
            if (params := [p for g in optimizer(model, name).param_groups for p in g["params"] if p.grad is not None])
        }
    assert set(norms[None]) == set(norms[1e-3]) and len(norms[None]) >= 2
    assert all(norm > 1e-3 for norm in norms[None].values()), "without clipping the gradients are larger"
    assert all(norm <= 1e-3 * (1 + 1e-4) for norm in norms[1e-3].values()), norms[1e-3]

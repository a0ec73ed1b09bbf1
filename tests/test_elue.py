"""ELUE honours the SB3 contract: learn, predict, seeding, save/load, buffers, callbacks, evaluation, bad input."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_elue import ELUE, MultiTaskReplayBuffer, make_meta_vec_env
from sb3_elue.envs import NEW_TASK_KEY, TRANSITION_KEY
from tiny import TINY

ENV_ID = "sb3_elue/PointGoal-v0"


def tiny_model(env=None, **kwargs) -> ELUE:
    env = env if env is not None else make_meta_vec_env(ENV_ID, n_envs=1, seed=0)
    return ELUE("BeliefPolicy", env, seed=0, **{**TINY, **kwargs})


def parameters(model: ELUE) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


@pytest.mark.parametrize("n_envs", [1, 3])
def test_learn_dummy_vec_env(n_envs):
    model = tiny_model(make_meta_vec_env(ENV_ID, n_envs=n_envs, seed=0))
    before = parameters(model).clone()
    model.learn(120)
    assert model.num_timesteps >= 120
    assert model.replay_buffer.size() == model.num_timesteps
    assert not th.equal(before, parameters(model)), "training must change the parameters"


def test_learn_subproc_vec_env():
    env = make_meta_vec_env(ENV_ID, n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    model = tiny_model(env)
    model.learn(100)
    assert len(model.replay_buffer.task_ids()) >= 2
    env.close()


def test_predict_single_and_batched_observation():
    model = tiny_model()
    env = gym.make(ENV_ID, split="test", seed=1)
    obs, _ = env.reset()
    action, state = model.predict(obs)
    assert action.shape == env.action_space.shape and env.action_space.contains(action.astype(np.float32))
    assert state is not None and state[1].shape == (1, 1) and state[1][0, 0] == 0.0  # new task: nothing yet
    vec = make_meta_vec_env(ENV_ID, n_envs=4, seed=0)
    actions, states = model.predict(vec.reset(), deterministic=True)
    assert actions.shape == (4, 2) and states[0].shape == (4, 8)


def test_belief_accumulates_from_state_and_resets_on_new_task():
    model = tiny_model(policy_kwargs={**TINY["policy_kwargs"], "online_belief_limit": None})
    vec = make_meta_vec_env(ENV_ID, n_envs=1, seed=0, episodes_per_task=2)
    obs, state = vec.reset(), None
    counts = []
    for _ in range(45):  # 2 episodes of 20 steps make a trial, then a new task
        action, state = model.predict(obs, state=state)
        counts.append(int(state[1][0, 0]))
        obs, *_ = vec.step(action)
    assert counts[:3] == [0, 1, 2]
    assert counts[20] == 20, "the belief carries across the episodes of a trial"
    assert counts[39] == 39 and counts[40] == 0, "a new task resets the belief"
    # Without state, only the observation's own transition is used.
    _, fresh = model.predict(obs)
    assert fresh[1][0, 0] <= 1


def test_belief_is_fixed_after_the_online_limit():
    model = tiny_model(policy_kwargs={**TINY["policy_kwargs"], "online_belief_limit": 5})
    vec = make_meta_vec_env(ENV_ID, n_envs=1, seed=0)
    obs, state = vec.reset(), None
    for _ in range(10):
        action, state = model.predict(obs, state=state)
        obs, *_ = vec.step(action)
    assert state[1][0, 0] == 5


def test_sliding_window_belief_is_the_encoder_on_the_last_transitions():
    """With online_belief_window, the running belief equals encoding the window's transitions afresh (O(1) steps)."""
    window = 7
    model = tiny_model(policy_kwargs={**TINY["policy_kwargs"], "online_belief_limit": window, "online_belief_window": True})
    encoder = model.policy.encoder
    vec = make_meta_vec_env(ENV_ID, n_envs=1, seed=0, episodes_per_task=3)
    obs, state, seen, longest = vec.reset(), None, [], 0
    for step in range(65):  # 3 episodes of 20 steps make a trial: the ring wraps several times, then a new task
        if obs[NEW_TASK_KEY][0, 0] > 0.5:
            longest, seen = max(longest, len(seen)), []
        else:
            seen.append(th.as_tensor(obs[TRANSITION_KEY][0]))
        action, state = model.predict(obs, state=state)
        assert int(state[1][0, 0]) == min(len(seen), window), step
        with th.no_grad():
            expected = encoder.features(th.stack(seen[-window:])).sum(dim=0) if seen else th.zeros(encoder.representation_dim)
        np.testing.assert_allclose(state[0][0], expected.numpy(), rtol=1e-5, atol=1e-5)
        obs, *_ = vec.step(action)
    assert longest > 2 * window and 0 < len(seen) < window  # wrapped, then reset by the new task


def test_save_load_same_actions_and_learning_continues(tmp_path):
    model = tiny_model()
    model.learn(100)
    obs = make_meta_vec_env(ENV_ID, n_envs=1, seed=3).reset()
    obs[TRANSITION_KEY][:] = 0.3
    obs[NEW_TASK_KEY][:] = 0.0
    actions, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "elue")

    loaded = ELUE.load(tmp_path / "elue", env=make_meta_vec_env(ENV_ID, n_envs=2, seed=0))
    assert loaded.n_envs == 2
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions, rtol=0, atol=0)
    for name in ("actor", "critic", "embedding"):
        original, restored = getattr(model, name).optimizer.state_dict(), getattr(loaded, name).optimizer.state_dict()
        assert original["state"].keys() == restored["state"].keys() and len(restored["state"]) > 0
    before = parameters(loaded).clone()
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps >= 200
    assert not th.equal(before, parameters(loaded))


def test_replay_buffer_round_trip(tmp_path):
    model = tiny_model()
    model.learn(100)
    model.save_replay_buffer(tmp_path / "buffer")
    fresh = tiny_model()
    fresh.load_replay_buffer(tmp_path / "buffer")
    assert isinstance(fresh.replay_buffer, MultiTaskReplayBuffer)
    assert fresh.replay_buffer.size() == model.replay_buffer.size()
    for task in model.replay_buffer.task_ids():
        assert fresh.replay_buffer.task_size(task) == model.replay_buffer.task_size(task)


def test_callbacks_and_progress_bar(tmp_path):
    eval_env = make_meta_vec_env(ENV_ID, split="test", n_envs=1, seed=1)
    callbacks = [
        EvalCallback(eval_env, eval_freq=50, n_eval_episodes=2, best_model_save_path=str(tmp_path), verbose=0),
        CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt"), name_prefix="elue"),
    ]
    tiny_model().learn(110, callback=callbacks, progress_bar=True)
    assert (tmp_path / "best_model.zip").exists()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir())[:1] == ["elue_100_steps.zip"]


def test_evaluate_policy_updates_the_belief():
    model = tiny_model()
    seen_counts = []
    predict = model.predict

    def spy(observation, state=None, episode_start=None, deterministic=False):
        actions, new_state = predict(observation, state, episode_start, deterministic)
        seen_counts.append(int(new_state[1].max()))
        return actions, new_state

    model.predict = spy  # type: ignore[method-assign]
    mean_return, _ = evaluate_policy(model, make_meta_vec_env(ENV_ID, split="test", seed=1), n_eval_episodes=2)
    assert np.isfinite(mean_return)
    assert max(seen_counts) == TINY["max_context"], "evaluate_policy must carry the belief state from step to step"


@pytest.mark.parametrize("variant", [dict(use_embedding=False), dict(ent_coef=0.1)])
def test_ablations_train(variant):
    model = tiny_model(**variant)
    before = parameters(model).clone()
    model.learn(100)
    assert not th.equal(before, parameters(model))
    if not variant.get("use_embedding", True):
        assert model.policy.embedding is None and model.policy.belief_dim == 0


def test_bad_input_messages():
    with pytest.raises(ValueError, match="meta env"):
        ELUE("BeliefPolicy", "Pendulum-v1")
    with pytest.raises(ValueError, match="max_context"):
        tiny_model(max_context=0)
    with pytest.raises(ValueError, match="multiple of meta_batch_size"):
        tiny_model(batch_size=30, meta_batch_size=4)
    with pytest.raises(ValueError, match="bottleneck_coef"):
        tiny_model(bottleneck_coef={"pi": 0.1})


def test_discrete_actions_are_rejected():
    class DiscreteMeta(gym.Env):
        observation_space = gym.spaces.Dict(
            {k: gym.spaces.Box(-1, 1, (1,)) for k in ("observation", "transition", "new_task")}
        )
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(AssertionError, match="action spaces"):
        ELUE("BeliefPolicy", DiscreteMeta())


def test_load_with_other_spaces_names_both(tmp_path):
    tiny_model().save(tmp_path / "elue")
    other = make_meta_vec_env("sb3_elue/HalfCheetahVel-v0", seed=0)
    with pytest.raises(ValueError, match=r"trained on observation space .* but the env has"):
        ELUE.load(tmp_path / "elue", env=other)


def test_the_callers_policy_kwargs_are_not_modified():
    policy_kwargs = dict(TINY["policy_kwargs"])
    tiny_model(policy_kwargs=policy_kwargs)
    assert policy_kwargs == TINY["policy_kwargs"]


def test_device_auto_picks_cuda_where_there_is_one():
    model = tiny_model(device="auto")
    expected = "cuda" if th.cuda.is_available() else "cpu"
    assert model.device.type == expected
    assert {p.device.type for p in model.policy.parameters()} == {expected}


def test_action_entropy_beside_the_bottleneck_is_learned_saved_and_checked(tmp_path):
    model = tiny_model(action_ent_coef="auto_0.5")
    model.learn(150)
    learned = float(model.log_action_ent_coef.detach().exp())
    assert learned != pytest.approx(0.5), "'auto' tunes alpha towards the target entropy"
    model.save(tmp_path / "elue")
    loaded = ELUE.load(tmp_path / "elue")
    assert float(loaded.log_action_ent_coef.detach().exp()) == pytest.approx(learned)
    assert loaded.action_ent_coef_optimizer.state_dict()["state"], "alpha's optimizer state is restored too"
    with pytest.raises(ValueError, match="cannot both be set"):
        tiny_model(action_ent_coef=0.1, ent_coef=0.1)
    with pytest.raises(ValueError, match="must be None, a float"):
        tiny_model(action_ent_coef="learned")

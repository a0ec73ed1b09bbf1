"""What SB3 users try first and must not get silently: wrappers that break the belief, SB3's policy names, budgets
that take no gradient step. One list of checks, run for every meta-RL algorithm."""

import warnings

import pytest
from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize
from tiny import ENV_ID

from sb3_elue import MetaEvalCallback, make_meta_vec_env
from sb3_elue.common.evaluation import evaluate_meta


def env():
    return make_meta_vec_env(ENV_ID, n_envs=1, seed=0)


@pytest.mark.parametrize(
    "wrap, name",
    [
        (lambda e: VecNormalize(e, norm_obs_keys=["observation"]), "VecNormalize"),
        (lambda e: VecFrameStack(e, 2), "VecFrameStack"),
    ],
)
def test_wrappers_that_break_the_belief_are_refused(algorithm, tmp_path, wrap, name):
    with pytest.raises(ValueError, match=f"wrapped in {name}.*remove the {name} wrapper"):
        algorithm.model(wrap(env()))
    model = algorithm.model(env())
    with pytest.raises(ValueError, match=f"wrapped in {name}"):
        model.set_env(wrap(env()))
    model.save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match=f"wrapped in {name}"):
        algorithm.cls.load(tmp_path / "model.zip", env=wrap(env()))


@pytest.mark.parametrize("name", ["MlpPolicy", "MultiInputPolicy"])
def test_sb3_policy_names_point_to_the_algorithms_policy(algorithm, name):
    cls, policy = algorithm.cls, algorithm.policy
    with pytest.raises(ValueError, match=f"Unknown policy '{name}' for {cls.__name__}.*does not apply.*'{policy}'"):
        cls(name, env(), **algorithm.settings)


def test_a_budget_within_learning_starts_warns(algorithm):
    model = algorithm.model(learning_starts=50)
    with pytest.warns(UserWarning, match="learn\\(\\) ends at 40 env steps but learning_starts is 50: no gradient step"):
        model.learn(40)
    assert model._n_updates == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # continuing past learning_starts takes gradient steps: no warning
        model.learn(20, reset_num_timesteps=False)
    assert model._n_updates > 0


def test_meta_eval_callback_is_importable_from_the_top_level():
    from sb3_elue.common.callbacks import MetaEvalCallback as where_it_lives

    assert MetaEvalCallback is where_it_lives


def test_meta_testing_on_another_task_draw_warns_and_the_draw_is_saved(algorithm, tmp_path):
    """PointGoal draws its test goals after its train goals: a test env made without the training num_train_tasks
    holds other goals, here some of the model's training goals."""
    trained_on = make_meta_vec_env(ENV_ID, n_envs=1, seed=0, num_train_tasks=50)
    algorithm.model(trained_on).save(tmp_path / "model.zip")
    model = algorithm.cls.load(tmp_path / "model.zip")
    assert model.train_task_draw == {"num_train_tasks": 50, "num_test_tasks": 24, "task_seed": 0}
    other_draw = make_meta_vec_env(ENV_ID, split="test", seed=1)
    with pytest.warns(UserWarning, match="may include the model's training tasks.*num_train_tasks=50, num_test_tasks=24"):
        evaluate_meta(model, other_draw, n_tasks=1, episodes_per_task=1)
    with pytest.warns(UserWarning, match="are not the held-out tasks of its draw"):
        evaluate_meta(model, make_meta_vec_env(ENV_ID, split="test", num_train_tasks=50, task_seed=1), 1, 1)
    with pytest.warns(UserWarning, match=r"adapt\(\): the model meta-trained on the train split"):
        model.adapt(other_draw, 20, learning_starts=20)
    same_draw = make_meta_vec_env(ENV_ID, split="test", seed=1, num_train_tasks=50)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evaluate_meta(algorithm.cls.load(tmp_path / "model.zip", env=same_draw), same_draw, 1, 1)

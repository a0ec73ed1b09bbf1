"""Meta-test adaptation (Algorithm 2), evaluate_meta, MetaEvalCallback, the Meta-World adapter and the adapt CLI."""

import csv
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import configure
from tiny import ENV_ID, TINY

from sb3_elue import ELUE, MetaTaskEnv, make_meta_vec_env
from sb3_elue.adapt import _parser, load_for_adaptation, main, parse_env_kwargs
from sb3_elue.common.adaptation import get_adaptation_mode
from sb3_elue.common.callbacks import MetaEvalCallback
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.common.networks import NETWORK_KEYS
from sb3_elue.demo import POINT_GOAL_ENV_KWARGS, POINT_GOAL_HYPERPARAMS
from sb3_elue.elue.adaptation import ELUE_ADAPTATION_MODES, AdaptedBeliefPolicy
from sb3_elue.elue.metaworld_agent import MetaWorldAgent
from sb3_elue.envs import NEW_TASK_KEY, TRANSITION_KEY
from sb3_elue.envs.point import PointGoalEnv, point_goal_tasks

# A fifth of the demo's meta-training (test_learning.py checks that the full one beats the prior belief): enough for
# the belief to steer the policy and for fine-tuning to have something to improve.
TRAIN_STEPS = 3000
N_TEST_TASKS = 10
# Short adaptation runs: 6 episodes of 20 steps, the belief fixed after 2, then a gradient step per env step.
ADAPT = dict(total_timesteps=120, learning_starts=40, batch_size=32, seed=0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A PointGoal model meta-trained once for the module (about 30 s on one thread), saved."""
    model = ELUE("BeliefPolicy", make_meta_vec_env(ENV_ID, seed=0, **POINT_GOAL_ENV_KWARGS), seed=0, **POINT_GOAL_HYPERPARAMS)
    model.learn(TRAIN_STEPS)
    path = tmp_path_factory.mktemp("model") / "elue_point_goal.zip"
    model.save(path)
    return path


@pytest.fixture
def test_env():
    return make_meta_vec_env(ENV_ID, split="test", seed=1, **POINT_GOAL_ENV_KWARGS)


def flat(module: th.nn.Module) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in module.parameters()]).clone()


@pytest.mark.parametrize("mode", list(ELUE_ADAPTATION_MODES))
def test_each_mode_trains_what_it_should(trained, test_env, mode):
    model = ELUE.load(trained, env=test_env)
    phi, actor, critic = flat(model.policy.embedding), flat(model.policy.actor), flat(model.policy.critic)
    result = model.adapt(test_env, mode=mode, **ADAPT)

    policy = model.policy
    assert isinstance(policy, AdaptedBeliefPolicy) and policy.adaptation_mode == mode
    assert th.equal(flat(policy.embedding), phi), "phi is frozen in every mode"
    assert not any(p.requires_grad for p in policy.embedding.parameters())
    optimized = {
        id(p) for opt in (policy.actor.optimizer, policy.critic.optimizer) for g in opt.param_groups for p in g["params"]
    }
    assert not optimized & {id(p) for p in policy.embedding.parameters()}, "phi is in no adaptation optimizer"
    networks_changed = not th.equal(flat(policy.actor), actor) and not th.equal(flat(policy.critic), critic)
    assert networks_changed == (mode != "inference")
    if mode == "inference":
        assert th.equal(flat(policy.actor), actor) and th.equal(flat(policy.critic), critic)

    prior = policy.empty_belief(1)[0]
    assert not th.allclose(policy.initial_belief, prior), "the belief was updated during the initial sampling"
    for key in NETWORK_KEYS:
        belief = policy.adapted_belief[key]
        assert belief.requires_grad == (mode == "belgrad")
        assert th.equal(belief.detach(), policy.initial_belief) == (mode != "belgrad"), key
    assert (policy.belief_change() > 0) == (mode == "belgrad")

    np.testing.assert_array_equal(result.timesteps, [20, 40, 60, 80, 100, 120])
    assert result.returns.shape == result.successes.shape == (6,) and result.mode == mode
    assert result.task_id == 0


def test_adapted_model_saves_loads_and_acts_with_its_fixed_belief(trained, test_env, tmp_path):
    model = ELUE.load(trained, env=test_env)
    assert type(model.policy).__name__ == "BeliefPolicy", "a meta-trained zip loads as before"
    model.adapt(test_env, mode="belgrad", **ADAPT)
    model.save(tmp_path / "adapted")
    loaded = ELUE.load(tmp_path / "adapted", env=test_env)

    assert isinstance(loaded.policy, AdaptedBeliefPolicy) and loaded.policy.adaptation_mode == "belgrad"
    for name, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[name]), name
    saved_state = model.actor.optimizer.state_dict()["state"]
    assert len(loaded.actor.optimizer.state_dict()["state"]) == len(saved_state) > 0
    obs = test_env.reset()
    action, state = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, model.predict(obs, deterministic=True)[0])
    assert state is None
    obs[TRANSITION_KEY][:] = 0.7  # another context: the adapted model ignores it
    obs[NEW_TASK_KEY][:] = 0.0
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)


def test_adaptation_is_logged_to_csv_and_returned(trained, test_env, tmp_path):
    model = ELUE.load(trained, env=test_env)
    result = model.adapt(test_env, mode="nobelgrad", log_dir=str(tmp_path), **ADAPT)
    with open(tmp_path / "adapt_nobelgrad.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == len(result.returns) == 6
    np.testing.assert_allclose([float(r["adapt/episode_return"]) for r in rows], result.returns)
    assert [float(r["adapt/episode_success"]) for r in rows] == result.successes.tolist()
    assert rows[0]["adapt/q_loss"] == "" and float(rows[-1]["adapt/q_loss"]) > 0, "losses once gradient steps start"


@pytest.mark.slow
def test_nobelgrad_improves_on_the_test_task(trained, test_env):
    """Fine-tuning on the task's own data beats the fixed policy of inference (same task, same initial sampling)."""
    returns = {}
    for mode in ("inference", "nobelgrad"):
        model = ELUE.load(trained, env=test_env)
        returns[mode] = model.adapt(test_env, 600, mode=mode, learning_starts=100, seed=0).returns[-10:].mean()
    assert returns["nobelgrad"] > returns["inference"] + 1.0, returns


def online_minus_prior(model: ELUE, env) -> float:
    """Mean absolute difference of the per-task, per-episode returns with the online and the prior belief."""
    online = evaluate_meta(model, env, N_TEST_TASKS, episodes_per_task=3)
    prior = evaluate_meta(model, env, N_TEST_TASKS, episodes_per_task=3, belief="prior")
    for evaluation in (online, prior):
        assert evaluation.returns.shape == evaluation.successes.shape == (N_TEST_TASKS, 3)
        assert evaluation.mean.shape == evaluation.std.shape == evaluation.success_rate.shape == (3,)
        assert evaluation.task_ids == list(range(N_TEST_TASKS))
    np.testing.assert_array_equal(prior.returns[:, 0], prior.returns[:, 2])  # a fixed prior: every episode alike
    assert not np.array_equal(online.returns[:, 0], online.returns[:, 1]), "the belief carries across the trial"
    return float(np.abs(online.returns - prior.returns).mean())


@pytest.mark.slow
def test_evaluate_meta_shapes_and_training_makes_the_belief_matter(trained, test_env):
    untrained = ELUE(
        "BeliefPolicy", make_meta_vec_env(ENV_ID, seed=0, **POINT_GOAL_ENV_KWARGS), seed=0, **POINT_GOAL_HYPERPARAMS
    )
    before = online_minus_prior(untrained, test_env)
    after = online_minus_prior(ELUE.load(trained, env=test_env), test_env)
    assert after > 0.3 and after > 3 * before, f"|online - prior| return: untrained {before:.3f}, trained {after:.3f}"


def test_meta_eval_callback_logs_first_and_third_episode_and_saves_best(tmp_path):
    model = ELUE("BeliefPolicy", make_meta_vec_env(ENV_ID, seed=0), seed=0, **TINY)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    eval_env = make_meta_vec_env(ENV_ID, split="test", seed=1)
    callback = MetaEvalCallback(
        eval_env, eval_freq=50, n_tasks=2, best_model_save_path=str(tmp_path), log_path=str(tmp_path), verbose=0
    )
    model.learn(110, callback=callback)

    assert [steps for steps, _ in callback.evaluations] == [50, 100]
    assert (tmp_path / "best_model.zip").exists()
    with open(tmp_path / "meta_eval.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert [int(r["time/total_timesteps"]) for r in rows] == [50, 100]
    last = callback.evaluations[-1][1]
    assert float(rows[-1]["eval/first_episode_return"]) == pytest.approx(last.mean[0])
    assert float(rows[-1]["eval/third_episode_return"]) == pytest.approx(last.mean[2])
    assert callback.best_first_episode_return == max(e.mean[0] for _, e in callback.evaluations)
    with open(tmp_path / "log" / "progress.csv", newline="") as file:
        logged = [r for r in csv.DictReader(file) if r.get("eval/first_episode_success", "") != ""]
    assert len(logged) == 2, "recorded under eval/ in the model's logger"


def test_meta_world_adapter_runs_metalearning_evaluation():
    """A real metalearning_evaluation on reach-v3, at a tiny budget: 2 tasks, 20-step episodes, 1 round."""
    from metaworld.evaluation import metalearning_evaluation

    ours = make_meta_vec_env("sb3_elue/ML1-reach-v3", num_tasks=2, max_episode_steps=20)
    policy_kwargs = {**TINY["policy_kwargs"], "online_belief_limit": None}
    kwargs = {**TINY, "learning_starts": 20, "rl_beliefs": "context", "policy_kwargs": policy_kwargs}
    model = ELUE("BeliefPolicy", ours, seed=0, **kwargs)
    envs = gym.make_vec("Meta-World/ML1-test", env_name="reach-v3", meta_batch_size=2, max_episode_steps=20, seed=0)
    agent = MetaWorldAgent(model)
    success_rate, mean_return, per_task = metalearning_evaluation(
        agent, envs, num_evals=1, adaptation_steps=1, adaptation_episodes=2, evaluation_episodes=2
    )
    envs.close()
    assert 0.0 <= success_rate <= 1.0 and np.isfinite(mean_return) and set(per_task) == {"reach-v3"}
    # 2 adaptation episodes of 20 steps per sub-env, each episode's last transition dropped (no final observation).
    np.testing.assert_array_equal(agent._state[1].cpu().numpy(), [[38.0], [38.0]])
    fixed = agent._fixed_belief
    assert th.equal(fixed, model.policy.encoder.belief(*agent._state)), "fixed at adapt(), unchanged by evaluation"
    assert not th.allclose(fixed[0], fixed[1]), "one belief per sub-env (task)"


def test_adapt_cli_writes_csv_png_and_model(trained, tmp_path, capsys):
    common = ["--model", str(trained), "--env", ENV_ID, "--timesteps", "80", "--out", str(tmp_path)]
    small = ["--learning-starts", "40", "--batch-size", "32", "--threads", "1"]
    result = main([*common, "--mode", "belgrad", *small])
    main([*common, "--mode", "inference", *small])

    with open(tmp_path / "adapt_belgrad.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    np.testing.assert_allclose([float(r["adapt/episode_return"]) for r in rows], result["returns"])
    for name in ("adapt_belgrad.png", "adapt_inference.png", "adapt_modes.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert isinstance(ELUE.load(tmp_path / "elue_adapted_belgrad.zip").policy, AdaptedBeliefPolicy)
    assert "wrote csv" in capsys.readouterr().out


def test_adapt_cli_records_the_adapted_model_as_a_video(trained, tmp_path, capsys):
    from PIL import Image

    video = tmp_path / "trial.gif"
    common = ["--model", str(trained), "--env", ENV_ID, "--timesteps", "40", "--out", str(tmp_path), "--no-save"]
    main([*common, "--mode", "inference", "--learning-starts", "20", "--video", str(video), "--video-episodes", "2"])
    with Image.open(video) as gif:
        assert gif.n_frames == 2 * (1 + 20), "a frame after the reset and after each step of two 20-step episodes"
    assert f"wrote video: {video}" in capsys.readouterr().out


def test_adapt_cli_help_explains_every_flag(capsys):
    for action in _parser()._actions:
        assert action.help, f"{action.option_strings} has no help"
    with pytest.raises(SystemExit):
        main(["--help"])
    help_text = capsys.readouterr().out
    assert all(name in help_text for name in ELUE_ADAPTATION_MODES)


def test_unknown_mode_lists_the_valid_ones(trained, test_env):
    assert get_adaptation_mode("BelGrad", ELUE.adaptation_modes).name == "belgrad", "the paper's spelling"
    model = ELUE.load(trained, env=test_env)
    with pytest.raises(ValueError, match=r"Unknown adaptation mode 'maml'.*'inference'.*'nobelgrad'.*'belgrad'"):
        model.adapt(test_env, 40, mode="maml")
    assert type(model.policy).__name__ == "BeliefPolicy", "nothing was changed"


def point_env(observation_wrapper: bool = False, action_wrapper: bool = False) -> MetaTaskEnv:
    env: gym.Env = PointGoalEnv()
    if observation_wrapper:  # a 3-dim state
        space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        env = gym.wrappers.TransformObservation(env, lambda o: np.append(o, 0.0).astype(np.float32), space)
    if action_wrapper:  # actions in [-2, 2]
        env = gym.wrappers.RescaleAction(env, np.full(2, -2.0, np.float32), np.full(2, 2.0, np.float32))
    return MetaTaskEnv(env, list(point_goal_tasks(3, 5)))


@pytest.mark.parametrize("which", ["observation", "action"])
def test_other_spaces_give_an_error_naming_both(trained, test_env, which):
    env = point_env(observation_wrapper=which == "observation", action_wrapper=which == "action")
    pattern = f"(?s)another {which} space.*\n  model's {which} space: .*\n  env's {which} space: "
    with pytest.raises(ValueError, match=pattern):
        load_for_adaptation(str(trained), env)
    model = ELUE.load(trained, env=test_env)
    with pytest.raises(ValueError, match=pattern):
        model.adapt(env, 40)


def test_train_split_warns_and_adapting_twice_is_refused(trained):
    train_env = make_meta_vec_env(ENV_ID, split="train", seed=0)
    model = ELUE.load(trained, env=train_env)
    with pytest.warns(UserWarning, match="train-split env"):
        model.adapt(train_env, 20, mode="inference", learning_starts=20)
    with pytest.raises(ValueError, match="already adapted"):
        model.adapt(train_env, 20, mode="inference")


def test_adapt_cli_meta_tests_on_the_test_split_of_the_models_task_draw(tmp_path, tiny_elue):
    tiny_elue(make_meta_vec_env(ENV_ID, seed=0, num_train_tasks=50)).save(tmp_path / "model.zip")
    common = ["--model", str(tmp_path / "model.zip"), "--env", ENV_ID, "--timesteps", "20", "--out", str(tmp_path)]
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*task draw")
        main([*common, "--learning-starts", "20"])
    with pytest.warns(UserWarning, match="may include the model's training tasks"):  # a draw given is kept
        main([*common, "--learning-starts", "20", "--env-kwargs", "num_train_tasks:40"])


def test_adapt_cli_takes_any_saved_model_trained_on_several_envs(tmp_path, algorithm):
    cls, algo = algorithm.cls, algorithm.name
    model = algorithm.model(n_envs=2)
    model.learn(100)
    model.save(tmp_path / "model.zip")
    common = ["--model", str(tmp_path / "model.zip"), "--env", ENV_ID, "--timesteps", "80", "--out", str(tmp_path)]
    result = main([*common, "--learning-starts", "40", "--batch-size", "16"])
    assert result["mode"] == cls.default_adaptation_mode and len(result["returns"]) == 4
    adapted = cls.load(result["written"]["model"])
    assert result["written"]["model"].endswith(f"{algo.lower()}_adapted_{result['mode']}.zip")
    assert isinstance(adapted, cls)
    with pytest.raises(SystemExit):  # another algorithm's mode: an argparse error naming the valid ones
        main([*common, "--mode", "pearlorg" if algo == "ELUE" else "belgrad"])


def test_adapt_refuses_a_vec_env_of_several_envs(trained):
    envs = make_meta_vec_env(ENV_ID, n_envs=2, split="test", seed=1)
    model = ELUE.load(trained, env=envs)
    with pytest.raises(ValueError, match="holds 2 envs: make it with make_meta_vec_env\\(env_id, n_envs=1"):
        model.adapt(envs, 40)


def test_a_training_mode_within_the_initial_sampling_warns_and_is_named_inference(trained, tmp_path):
    common = ["--model", str(trained), "--env", ENV_ID, "--timesteps", "40", "--out", str(tmp_path)]
    with pytest.warns(UserWarning, match="mode='belgrad'.*no gradient step, so it runs \\(and is named\\) as 'inference'"):
        result = main([*common, "--mode", "belgrad", "--learning-starts", "40", "--threads", "1"])
    assert result["mode"] == "inference"
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix in (".csv", ".zip")) == [
        "adapt_inference.csv",
        "elue_adapted_inference.zip",
    ]
    assert ELUE.load(tmp_path / "elue_adapted_inference.zip").policy.adaptation_mode == "inference"


def test_env_kwargs_take_the_zoo_syntax_and_json():
    zoo_style = parse_env_kwargs(["max_episode_steps:15", "goal_radius:0.5", "name:'a:b'"])
    assert zoo_style == {"max_episode_steps": 15, "goal_radius": 0.5, "name": "a:b"}
    assert parse_env_kwargs(['{"max_episode_steps": 15}']) == {"max_episode_steps": 15}
    with pytest.raises(SystemExit):
        main(["--model", "m.zip", "--env", ENV_ID, "--timesteps", "1", "--out", "x", "--env-kwargs", "max_episode_steps"])

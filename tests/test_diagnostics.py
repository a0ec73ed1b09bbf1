"""belief_diagnostics (sb3_elue/elue/diagnostics.py) and its CLI; the policy benchmarks policy_diagnostics, object_progress."""

import importlib
import json
import math

import numpy as np
import pytest
import torch as th
from scripts import BENCHMARKS, load_benchmark
from tiny import ENV_ID, TINY

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.evaluation import evaluate_meta
from sb3_elue.elue.diagnostics import (
    BELIEF_METRICS,
    TASK_DECODING_METRICS,
    belief_diagnostics,
    belief_drift,
    belief_probe,
    task_decoding,
)
from sb3_elue.elue.embedding import embedding_loss
from sb3_elue.envs.vec_env import unwrap_meta_env

# The behavioural check's embedding: TINY's RL networks, the demo's encoder and decoders and context. With TINY's
# own (max_context 8, f and g [32]) the posterior collapses to the prior within 1000 steps on random-action data.
EMBEDDING = dict(
    max_context=20,
    learning_rate=1e-3,
    policy_kwargs=dict(net_arch=[32, 32], encoder_arch=dict(f=[64], g=[64]), decoder_arch=[64, 64], representation_dim=16),
)


def collected_model(steps: int, **kwargs) -> ELUE:
    """A tiny untrained ELUE with ``steps`` random-action steps of PointGoal in its buffer (no gradient step)."""
    model = ELUE("BeliefPolicy", make_meta_vec_env(ENV_ID, seed=0), seed=0, **{**TINY, **kwargs})
    model.learning_starts, model.gradient_steps = steps, 0
    model.learn(steps)
    return model


def parameters(model: ELUE) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def load_cli():
    return load_benchmark("belief_diagnostics")


@pytest.fixture(scope="module")
def model() -> ELUE:
    return collected_model(400)


def test_belief_drift_is_the_move_of_mu_in_units_of_the_spread_between_tasks(model):
    probe = belief_probe(model, seed=0)
    assert belief_drift(model, probe) == 0.0
    mu_bias = model.embedding.encoder.g[-1].bias  # g's last layer: mu is the first latent_dim outputs
    shift = th.zeros_like(mu_bias)
    shift[: model.embedding.encoder.latent_dim] = 0.3
    with th.no_grad():
        mu_bias += shift
    try:
        mu = probe.mu.reshape(probe.n_tasks, -1, probe.mu.shape[-1])
        between = float(mu.mean(dim=1).var(dim=0).sum()) ** 0.5  # unchanged by a common shift of every mu
        expected = 0.3 * model.embedding.encoder.latent_dim**0.5 / between
        assert belief_drift(model, probe) == pytest.approx(expected, rel=1e-4)
    finally:
        with th.no_grad():
            mu_bias -= shift


def test_task_decoding_tells_a_smooth_code_of_the_task_from_labels():
    """mu a smooth function of the goal decodes on held-out tasks; the same mus assigned to shuffled tasks do not."""
    rng = np.random.default_rng(0)
    angles = np.sort(rng.uniform(0, np.pi, 30))
    goals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    smooth = np.tanh(goals @ rng.normal(size=(2, 5)))[:, None, :] + 0.01 * rng.normal(size=(30, 4, 5))
    labels = smooth[rng.permutation(30)]  # each task still has its own, separated mu, but neighbours are scattered
    good, bad = task_decoding(smooth, goals), task_decoding(labels, goals)
    assert good["task_decoding_error"] < 0.1 and good["nearest_task_distance_ratio"] < 1.5, good
    assert bad["task_decoding_error"] > 0.8 and bad["nearest_task_distance_ratio"] > 5, bad
    with pytest.raises(ValueError, match="at least 3 tasks"):
        task_decoding(smooth[:2], goals[:2])


def test_keys_finite_and_consistent(model):
    before = parameters(model).clone()
    torch_rng = th.get_rng_state()
    metrics = belief_diagnostics(model)
    assert list(metrics) == list(BELIEF_METRICS)
    assert all(type(value) is float and math.isfinite(value) for value in metrics.values()), metrics
    assert metrics["reward_gain"] == metrics["reward_nll_prior"] - metrics["reward_nll_own"]
    assert metrics["reward_other_gap"] == metrics["reward_nll_other"] - metrics["reward_nll_own"]
    assert metrics["state_gain"] == metrics["state_nll_prior"] - metrics["state_nll_own"]
    assert metrics["sigma_over_within"] == pytest.approx(metrics["sigma"] / metrics["mu_within_std"])
    assert 0.0 < metrics["sigma"] <= 1.0 + 1e-6 and metrics["kl"] >= 0.0
    assert th.equal(before, parameters(model)), "the diagnostics must not change the parameters"
    assert th.equal(torch_rng, th.get_rng_state()), "torch's RNG is not used"
    # Other sizes, and fewer tasks than asked for
    small = belief_diagnostics(model, n_tasks=2, n_contexts=3, context_size=3, n_heldout=2)
    assert all(math.isfinite(value) for value in small.values())
    assert all(math.isfinite(value) for value in belief_diagnostics(model, n_tasks=100).values())


def test_in_trial_contexts_are_the_start_of_a_stored_trial_and_windows_consecutive_steps(model):
    from sb3_elue.elue.diagnostics import _draw

    obs_dim = model.embedding.obs_dim
    tasks = np.repeat(model.replay_buffer.task_ids()[:3], 4)
    k = 8  # within the first of PointGoal's 20-step episodes
    for source, in_order in (("trajectory", True), ("buffer", False)):
        context, held_out = _draw(model.replay_buffer, tasks, k, 5, 0, source)
        assert context.shape[:2] == (len(tasks), k) and held_out.shape[:2] == (len(tasks), 5)
        # consecutive steps of one trial: each transition's next state is the following one's state
        chained = th.allclose(context[:, :-1, -obs_dim:], context[:, 1:, :obs_dim])
        assert chained == in_order, source
    # 400 steps hold one trial per task: every in-trial context of a task is that trial's start, so mu cannot move
    assert all(model.replay_buffer._trial_starts[slot].sum() == 1 for slot in range(model.replay_buffer._n_slots))
    metrics = belief_diagnostics(model, context_size=k, context_source="trajectory", seed=0)
    assert metrics["mu_within_std"] == 0.0 and metrics["sigma_over_within"] == math.inf
    assert belief_diagnostics(model, context_size=k, seed=0)["mu_within_std"] > 0.0
    # windows are consecutive steps from anywhere in the trial: within 8 steps of 20-step episodes the chain breaks
    # at most once (an episode's reset), and windows do not all start where the trial does
    windows, _ = _draw(model.replay_buffer, tasks, k, 5, 0, "window")
    prefixes, _ = _draw(model.replay_buffer, tasks, k, 5, 0, "trajectory")
    breaks = (~th.isclose(windows[:, :-1, -obs_dim:], windows[:, 1:, :obs_dim]).all(dim=-1)).sum(dim=1)
    assert (breaks <= 1).all() and (breaks == 0).any()
    assert not th.equal(windows[:, 0], prefixes[:, 0])
    assert belief_diagnostics(model, context_size=k, context_source="window", seed=0)["mu_within_std"] > 0.0
    with pytest.raises(ValueError, match="context_source must be one of"):
        belief_diagnostics(model, context_source="episodes")


def test_seed_reproducible_and_leaves_numpy_rng():
    model = collected_model(200)
    state = np.random.get_state()
    first = belief_diagnostics(model, seed=3)
    after = np.random.get_state()
    assert np.array_equal(state[1], after[1]) and state[2] == after[2], "with a seed numpy's global state is restored"
    assert belief_diagnostics(model, seed=3) == first
    belief_diagnostics(model)
    assert not np.array_equal(np.random.get_state()[1], state[1]), "without a seed the global RNG advances"


def test_errors(model):
    no_embedding = collected_model(100, use_embedding=False)
    with pytest.raises(ValueError, match="use_embedding=False"):
        belief_diagnostics(no_embedding)
    one_task = collected_model(40)  # one trial: 2 episodes of 20 steps of one task
    assert len(one_task.replay_buffer.task_ids()) == 1
    with pytest.raises(ValueError, match="at least 2 tasks"):
        belief_diagnostics(one_task)
    empty = ELUE("BeliefPolicy", make_meta_vec_env(ENV_ID, seed=0), seed=0, **TINY)
    with pytest.raises(ValueError, match="got 0"):
        belief_diagnostics(empty)
    for kwargs in (dict(n_tasks=1), dict(n_contexts=1), dict(context_size=0), dict(n_heldout=0)):
        with pytest.raises(ValueError, match=">= "):
            belief_diagnostics(model, **kwargs)


def train_embedding_on_rewards(model: ELUE, steps: int) -> None:
    """
    Embedding-only steps on the reward and KL terms of ELUE's embedding loss, contexts as in ELUE's embedding step.
    The next-state term is left out: PointGoal's dynamics do not depend on the task, and with that term (as the
    paper writes it) the belief takes thousands of steps to carry the goal (measured: docs/diagnostics.md).
    """
    assert model.embedding is not None
    k = model.max_context
    for _ in range(steps):
        tasks = model.replay_buffer.task_ids()
        context = model.replay_buffer.sample_tasks(tasks, k).transitions()
        sizes = th.randint(1, k + 1, (len(tasks), 1))
        mask = (th.arange(k).unsqueeze(0) < sizes).float().unsqueeze(-1)
        result = embedding_loss(model.embedding, context, mask, model.kl_weight)
        model.embedding.optimizer.zero_grad()
        (result.reward_nll + model.kl_weight * result.kl).backward()
        model.embedding.optimizer.step()


@pytest.mark.slow
def test_trained_embedding_carries_the_task():
    model = collected_model(800, **EMBEDDING)
    untrained = belief_diagnostics(model, seed=0)
    train_embedding_on_rewards(model, 1000)
    trained = belief_diagnostics(model, seed=0)
    assert abs(untrained["reward_other_gap"]) < 0.05, untrained  # a random encoder's belief is noise to the decoder
    assert trained["reward_gain"] > 0.0, trained
    assert trained["reward_other_gap"] > 0.0, trained
    assert trained["between_within_ratio"] > untrained["between_within_ratio"], (untrained, trained)


def test_cli_end_to_end(tmp_path, capsys):
    cli = load_cli()
    model = collected_model(200)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    before = parameters(model)
    out = tmp_path / "report.json"

    args = ["--model", str(tmp_path / "model.zip"), "--env", ENV_ID, "--seed", "1", "--tasks", "4", "--contexts", "4"]
    metrics = cli.main([*args, "--steps", "240", "--json", str(out)])
    printed = capsys.readouterr().out
    assert all(name in printed for name in BELIEF_METRICS) and "healthy" in printed
    report = json.loads(out.read_text())
    assert report["metrics"] == metrics and report["steps_collected"] == 240 and report["tasks_with_data"] >= 2
    assert report["transitions"] == 240

    # From the saved buffer: the same numbers as belief_diagnostics on the model that wrote it
    from_buffer = cli.main([*args, "--replay-buffer", str(tmp_path / "buffer.pkl"), "--env-kwargs", '{"num_tasks": 40}'])
    assert from_buffer == belief_diagnostics(model, 4, 4, seed=1)
    assert th.equal(before, parameters(ELUE.load(tmp_path / "model.zip")))


def test_cli_refit_changes_the_belief_in_memory_only(tmp_path):
    cli = load_cli()
    model = collected_model(200)
    model.save(tmp_path / "model")
    out = tmp_path / "report.json"
    refit = ["--refit-steps", "30", "--refit-kwargs", '{"context_source": "trajectory", "embedding_target": "held_out"}']
    args = ["--model", str(tmp_path / "model.zip"), "--env", ENV_ID, "--tasks", "4", "--contexts", "4", "--steps", "200"]
    metrics = cli.main([*args, *refit, "--json", str(out)])
    report = json.loads(out.read_text())
    assert report["metrics"] == metrics and report["refit_steps"] == 30
    assert report["refitted"] != report["metrics"], "30 embedding steps move the belief"
    assert th.equal(parameters(model), parameters(ELUE.load(tmp_path / "model.zip"))), "the saved model is unchanged"
    with pytest.raises(ValueError, match="accepts only"):
        cli.main([*args, "--refit-steps", "1", "--refit-kwargs", '{"learning_rate": 1.0}'])
    with pytest.raises(ValueError, match="context_source must be one of"):
        cli.main([*args, "--refit-steps", "1", "--refit-kwargs", '{"context_source": "episodes"}'])


def test_cli_returns_score_the_policy_with_four_beliefs(tmp_path):
    cli = load_cli()
    model = collected_model(200)
    model.save(tmp_path / "model")
    out = tmp_path / "report.json"
    args = ["--model", str(tmp_path / "model.zip"), "--env", ENV_ID, "--tasks", "4", "--contexts", "4", "--steps", "200"]
    cli.main([*args, "--returns", "3", "--task-decoding", "--json", str(out)])
    report = json.loads(out.read_text())
    returns = report["returns"]
    assert list(returns) == list(cli.RETURN_BELIEFS) and all(len(values) == 3 for values in returns.values())
    assert all(math.isfinite(value) for values in returns.values() for value in values)
    assert sorted(report["task_decoding"]) == sorted(TASK_DECODING_METRICS)
    assert all(math.isfinite(value) for value in report["task_decoding"].values())
    # the vectors are the tasks' own goals (PointGoal's tasks are its goals)
    env = make_meta_vec_env(ENV_ID, seed=0)
    meta = unwrap_meta_env(env.envs[0])
    ids = np.asarray(meta.task_ids[:3])
    np.testing.assert_allclose(cli.task_vectors(env, ids), np.asarray(meta.tasks[:3], dtype=np.float64), rtol=1e-6)


def test_fixed_belief_policy_acts_on_the_belief_it_is_given(model):
    from sb3_elue.elue.adaptation import fixed_belief_policy

    obs = model.env.reset()
    original = model.policy
    actions = []
    for sign in (1.0, -1.0):
        policy = fixed_belief_policy(model, th.full((model.policy.belief_dim,), 3.0 * sign))
        actions.append(policy.predict(obs, deterministic=True)[0])
    assert model.policy is original, "the model keeps its own policy"
    assert not np.allclose(*actions), "two beliefs, two actions"


def test_cli_collection_changes_no_parameter():
    cli = load_cli()
    model = collected_model(40)
    before, settings = parameters(model).clone(), (model.learning_starts, model.gradient_steps)
    cli.collect(model, 200)
    assert model.replay_buffer.size() == 240 and len(model.replay_buffer.task_ids()) >= 2
    assert th.equal(before, parameters(model)) and (model.learning_starts, model.gradient_steps) == settings


def test_training_logs_the_diagnostics_and_is_unchanged_by_them():
    """train/belief_* appear every diagnostics_interval steps; with or without them the run is the same."""
    runs = {}
    for interval in (None, 20):
        model = ELUE("BeliefPolicy", make_meta_vec_env(ENV_ID, seed=0), seed=0, diagnostics_interval=interval, **TINY)
        model.learn(200)
        runs[interval] = parameters(model)
        model.train(20, TINY["batch_size"])
        logged = {key for key in model.logger.name_to_value if key.startswith("train/belief_")}
        expected = {f"train/belief_{name}" for name in (*BELIEF_METRICS, "drift")}  # drift: from the 2nd interval on
        assert logged == (set() if interval is None else expected)
    assert th.equal(runs[None], runs[20])


def test_policy_diagnostics_score_one_whole_episode_per_task() -> None:
    benchmark = load_benchmark("policy_diagnostics")
    episode_length = 12
    env = make_meta_vec_env(ENV_ID, seed=0, task_sampling="cycle", episodes_per_task=1, max_episode_steps=episode_length)
    model = ELUE("BeliefPolicy", env, seed=0, **TINY)
    first, second = (benchmark.episode_diagnostics(model, env, samples=16, horizon=5) for _ in range(2))
    for episode in (first, second):
        assert episode["length"] == episode_length
        # an untrained policy explores every dimension and holds none at a bound
        assert min(episode["sampled_action_std"]) > 0.05
        assert max(episode["saturated_share"]) < 0.5
        assert episode["monte_carlo"] < 0  # PointGoal's rewards are minus distances
    assert first["return"] != second["return"]  # the second episode is on the next task


def test_object_progress_follows_the_object_over_the_evaluations_first_episodes(monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # it shares the evaluation's start states with meta_algorithms
    benchmark = importlib.import_module("object_progress")
    env = benchmark.meta_test_env("sb3_elue/ML1-dial-turn-v3", seed=0, env_kwargs={"max_episode_steps": 20})
    model = ELUE("BeliefPolicy", env, seed=0, **TINY)
    episodes = benchmark.first_episodes(model, env, n_tasks=2)
    evaluation = evaluate_meta(model, env, 2, episodes_per_task=1, seed=benchmark.EVAL_SEED)
    assert [episode["return"] for episode in episodes] == pytest.approx(evaluation.returns[:, 0].tolist())
    for episode in episodes:
        assert 0 < episode["min_distance"] <= min(episode["start_distance"], episode["end_distance"])
        assert episode["moved"] == float(episode["min_distance"] < episode["start_distance"] - benchmark.MOVED)
        assert (episode["solved_share"] > 0) == bool(episode["success"]) == (episode["success_step"] is not None)
    assert benchmark.summary(episodes)["return"] == pytest.approx(evaluation.mean[0])
    solved_at_5, unsolved = dict(episodes[0], success=1.0, success_step=5.0), dict(episodes[0], success=0.0)
    assert benchmark.summary([solved_at_5, unsolved])["success_step"] == 5.0  # over the episodes that succeeded

    point_goal = make_meta_vec_env(ENV_ID, split="test", seed=0, max_episode_steps=5)
    with pytest.raises(ValueError, match="obj_to_target"):  # PointGoal's info has no object
        benchmark.first_episodes(ELUE("BeliefPolicy", point_goal, seed=0, **TINY), point_goal, n_tasks=1)


def test_action_noise_records_pi2s_noise_on_one_bank_of_states(monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # it builds the agents with meta_algorithms
    benchmark = importlib.import_module("action_noise")
    tiny = {"learning_starts": 100, "policy_kwargs": {"net_arch": [32, 32], "action_log_std_min": -0.5}}
    records = benchmark.main(
        ["--algo", "noemb", "--env", ENV_ID, "--steps", "300", "--every", "100", "--override", json.dumps(tiny)]
    )
    assert [record["steps"] for record in records] == [100, 200, 300]
    assert all(record["log_std"] >= -0.5 for record in records), "the floor holds pi2's log-std"
    assert all(0 < record["spread_w_at_mean"] and 0 < record["spread"] for record in records)
    sac = benchmark.main(
        ["--algo", "sac", "--env", ENV_ID, "--steps", "200", "--every", "100", "--override", '{"learning_starts": 100}']
    )
    assert [record["steps"] for record in sac] == [100, 200] and sac[0]["alpha"] > sac[1]["alpha"]  # SAC's alpha falls

"""ELUE's own behaviour beyond the SB3 contract (tests/test_contract.py): the online belief, the ablations and its
arguments."""

import itertools
from collections import defaultdict

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from test_fused_update import fixed_batch
from tiny import ENV_ID, TINY

from sb3_elue import ELUE, make_meta_vec_env
from sb3_elue.common.train_logs import new_train_logs
from sb3_elue.elue import PAPER_BELIEF_TRAINING
from sb3_elue.envs import NEW_TASK_KEY, TRANSITION_KEY


def parameters(model) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def test_predict_state_is_the_belief_sum_and_count(tiny_elue):
    model = tiny_elue()
    obs, _ = gym.make(ENV_ID, split="test", seed=1).reset()
    _, state = model.predict(obs)
    assert state is not None and state[1].shape == (1, 1) and state[1][0, 0] == 0.0  # new task: nothing yet
    _, states = model.predict(make_meta_vec_env(ENV_ID, n_envs=4, seed=0).reset(), deterministic=True)
    assert [part.shape for part in states] == [(4, 8), (4, 1)]  # sum of f(c) (representation_dim 8) and count


def test_belief_accumulates_from_state_and_resets_on_new_task(tiny_elue):
    model = tiny_elue(rl_beliefs="context", policy_kwargs={**TINY["policy_kwargs"], "online_belief_limit": None})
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


def test_belief_is_fixed_after_the_online_limit(tiny_elue):
    model = tiny_elue(policy_kwargs={**TINY["policy_kwargs"], "online_belief_limit": 5})
    vec = make_meta_vec_env(ENV_ID, n_envs=1, seed=0)
    obs, state = vec.reset(), None
    for _ in range(10):
        action, state = model.predict(obs, state=state)
        obs, *_ = vec.step(action)
    assert state[1][0, 0] == 5


def test_sliding_window_belief_is_the_encoder_on_the_last_transitions(tiny_elue):
    """With online_belief_window, the running belief equals encoding the window's transitions afresh (O(1) steps)."""
    window = 7
    policy_kwargs = {**TINY["policy_kwargs"], "online_belief_limit": window, "online_belief_window": True}
    model = tiny_elue(rl_beliefs="context", policy_kwargs=policy_kwargs)  # history beliefs need a frozen belief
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


def test_product_aggregation_is_the_product_of_the_transitions_gaussian_factors(tiny_elue, tmp_path):
    """encoder_aggregation='product': the online belief is the product of f's per-transition Gaussians, and saves."""
    model = tiny_elue(policy_kwargs={**TINY["policy_kwargs"], "encoder_aggregation": "product"})
    encoder = model.policy.encoder
    assert encoder.g is None and encoder.representation_dim == 2 * encoder.latent_dim
    vec = make_meta_vec_env(ENV_ID, n_envs=1, seed=0)
    obs, state, seen = vec.reset(), None, []
    for _ in range(6):
        action, state = model.predict(obs, state=state)
        if obs[NEW_TASK_KEY][0, 0] < 0.5:
            seen.append(th.as_tensor(obs[TRANSITION_KEY][0]))
        obs, *_ = vec.step(action)
    with th.no_grad():
        mean, raw_variance = model.policy.encoder.f(th.stack(seen)).chunk(2, dim=-1)
        precision = 1.0 / th.nn.functional.softplus(raw_variance)
        expected_sigma = precision.sum(0).rsqrt()
        expected_mu = (precision * mean).sum(0) / precision.sum(0)
        mu, sigma = encoder.posterior(th.as_tensor(state[0]), th.as_tensor(state[1]))
    np.testing.assert_allclose(mu[0].numpy(), expected_mu.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(sigma[0].numpy(), expected_sigma.numpy(), rtol=1e-4, atol=1e-6)
    with th.no_grad():
        prior = encoder.belief(th.zeros(1, encoder.representation_dim), th.zeros(1, 1))
    assert prior.tolist() == [[0.0] * encoder.latent_dim + [1.0] * encoder.latent_dim]
    model.learn(200)
    model.save(tmp_path / "product")
    loaded = ELUE.load(tmp_path / "product", env=vec)
    assert loaded.policy.encoder_aggregation == "product" and loaded.policy.encoder.g is None
    with pytest.raises(ValueError, match="encoder_aggregation must be one of"):
        tiny_elue(policy_kwargs={**TINY["policy_kwargs"], "encoder_aggregation": "mean"})


def test_evaluate_policy_belief_reaches_the_online_limit(tiny_elue):
    """SB3's evaluate_policy carries the state (the contract), so the belief fills up to the policy's limit."""
    model = tiny_elue()
    counts = []
    predict = model.predict

    def spy(observation, state=None, episode_start=None, deterministic=False):
        actions, new_state = predict(observation, state, episode_start, deterministic)
        counts.append(int(new_state[1].max()))
        return actions, new_state

    model.predict = spy  # type: ignore[method-assign]
    evaluate_policy(model, make_meta_vec_env(ENV_ID, split="test", seed=1), n_eval_episodes=2)
    assert max(counts) == TINY["max_context"]


@pytest.mark.parametrize("variant", [dict(use_embedding=False), dict(ent_coef=0.1)])
def test_ablations_train(tiny_elue, variant):
    model = tiny_elue(**variant)
    before = parameters(model).clone()
    model.learn(100)
    assert not th.equal(before, parameters(model))
    if not variant.get("use_embedding", True):
        assert model.policy.embedding is None and model.policy.belief_dim == 0


@pytest.mark.parametrize("context_sizes", ["uniform", "max"])
def test_training_contexts_hold_the_sizes_asked_for(tiny_elue, context_sizes):
    model = tiny_elue(context_sizes=context_sizes)
    sizes: dict[str, set[int]] = {"embedding": set(), "rl": set()}
    context_rows = model._context_rows

    def spy(tasks, width, low, high, *args, **kwargs):
        rows = context_rows(tasks, width, low, high, *args, **kwargs)
        sizes["embedding" if high == model.max_context else "rl"].update(rows[2].flatten().int().tolist())
        return rows

    model._context_rows = spy  # type: ignore[method-assign]
    model.learn(TINY["learning_starts"] + 40)
    k = TINY["max_context"]
    if context_sizes == "max":
        assert sizes == {"embedding": {k}, "rl": {k - 1}}
    else:  # k uniform: the prior (an empty context) and the largest context both occur
        assert {1, k} <= sizes["embedding"] and {0, k - 1} <= sizes["rl"]


SAMPLER_OF_SOURCE = {"buffer": "sample_task_prefixes", "trajectory": "sample_trial_prefixes", "window": "sample_trial_windows"}


@pytest.mark.parametrize(
    "context_source, embedding_target",
    [
        ("buffer", "context"),
        ("trajectory", "context"),
        ("window", "context"),
        ("buffer", "held_out"),
        ("trajectory", "held_out"),
    ],
)
def test_training_contexts_come_from_the_source_asked_for(tiny_elue, context_source, embedding_target):
    # the paper's belief training, so that every context comes from context_source
    model = tiny_elue(**{**PAPER_BELIEF_TRAINING, "context_source": context_source, "embedding_target": embedding_target})
    buffer, calls = model.replay_buffer, dict.fromkeys(SAMPLER_OF_SOURCE.values(), 0)

    def counted(name):
        method = getattr(buffer, name)

        def spy(*args, **kwargs):
            calls[name] += 1
            return method(*args, **kwargs)

        return spy

    for name in calls:
        setattr(buffer, name, counted(name))
    model.learn(TINY["learning_starts"] + 20)
    used = SAMPLER_OF_SOURCE[context_source]
    if context_source == "trajectory" and embedding_target == "held_out":
        # the decoders' targets are uniform draws from the whole task buffer, one per embedding step
        assert calls["sample_trial_prefixes"] > 0
        assert calls["sample_task_prefixes"] == model._n_embedding_updates
    else:
        assert calls[used] > 0 and sum(calls.values()) == calls[used]
    assert buffer._trial_starts[: buffer._n_slots].any(), "the env's new_task flags are stored"


@pytest.mark.parametrize("rl_beliefs", ["history", "mixed"])
def test_history_beliefs_are_the_online_beliefs_the_transitions_were_collected_under(tiny_elue, rl_beliefs):
    """
    rl_beliefs="history": a drawn transition's b is the belief its action was chosen under, b' the next step's;
    "mixed": so for the first half of the meta-batch's tasks, and a context's belief shared per task for the rest.
    """
    model = tiny_elue(rl_beliefs=rl_beliefs, learning_starts=10_000)  # collects only: the encoder stays as it is
    encoder, step_of_action, acted_under = model.policy.embedding.encoder, {}, []

    class RecordBeliefs(BaseCallback):
        def _on_step(self) -> bool:
            step_of_action[tuple(self.locals["buffer_actions"][0].round(5))] = len(acted_under)  # random: unique
            sums, counts = (th.as_tensor(x) for x in self.model._policy_state[:2])
            acted_under.append((encoder.belief(sums, counts)[0], int(counts[0, 0])))
            return True

    with pytest.warns(UserWarning, match="no gradient step"):
        model.learn(200, callback=RecordBeliefs())
    np.random.seed(0)
    batch, belief, next_belief = model._rl_meta_batch(64)
    n_per_task = 64 // model.meta_batch_size
    n_history = len(batch.actions) if rl_beliefs == "history" else model.meta_batch_size // 2 * n_per_task
    steps = [step_of_action[tuple(a.round(5))] for a in batch.actions.numpy()]
    for row, step in enumerate(steps[:n_history]):
        th.testing.assert_close(belief[row], acted_under[step][0], atol=1e-5, rtol=1e-5)
    # b' is the belief the next step acted under, where that step is in the same trial (count 0: a new one began)
    same_trial = [
        (row, step + 1) for row, step in enumerate(steps[:n_history]) if step + 1 < 200 and acted_under[step + 1][1] > 0
    ]
    assert len(same_trial) > n_history // 2
    for row, step in same_trial:
        th.testing.assert_close(next_belief[row], acted_under[step][0], atol=1e-5, rtol=1e-5)
    if rl_beliefs == "mixed":
        context_beliefs = belief[n_history:].reshape(-1, n_per_task, belief.shape[-1])
        assert len(context_beliefs) == model.meta_batch_size - model.meta_batch_size // 2
        th.testing.assert_close(context_beliefs, context_beliefs[:, :1].expand_as(context_beliefs))
        acted = th.stack([acted_under[step][0] for step in steps[n_history:]])
        assert not th.allclose(belief[n_history:], acted, atol=1e-3), "the rest are not the beliefs acted under"


def test_the_embedding_step_can_draw_its_contexts_from_another_source(tiny_elue):
    """embedding_context_source="trajectory": the embedding step reads trial prefixes, the RL step's beliefs buffer draws."""
    model = tiny_elue(embedding_context_source="trajectory", embedding_target="held_out")
    buffer, phase = model.replay_buffer, {"now": "rl"}
    calls: dict[tuple[str, str], int] = defaultdict(int)

    def counted(name):
        method = getattr(buffer, name)

        def spy(*args, **kwargs):
            calls[phase["now"], name] += 1
            return method(*args, **kwargs)

        return spy

    for name in ("sample_task_prefixes", "sample_trial_prefixes"):
        setattr(buffer, name, counted(name))
    embedding_step = model._embedding_step

    def embedding_phase(logs):
        phase["now"] = "embedding"
        embedding_step(logs)
        phase["now"] = "rl"

    model._embedding_step = embedding_phase  # type: ignore[method-assign]
    model.learn(TINY["learning_starts"] + 20)
    steps = model._n_embedding_updates
    # one trial-prefix context and one uniform draw of held-out targets per embedding step
    assert calls["embedding", "sample_trial_prefixes"] == calls["embedding", "sample_task_prefixes"] == steps > 0
    assert calls["rl", "sample_trial_prefixes"] == 0 and calls["rl", "sample_task_prefixes"] > 0
    with pytest.raises(ValueError, match="context_source must be one of"):
        tiny_elue(embedding_context_source="trial")


@pytest.mark.parametrize("initial_actions", ["uniform", "prior_policy"])
def test_initial_sampling_acts_as_asked(tiny_elue, initial_actions):
    model = tiny_elue(initial_actions=initial_actions)
    predicted: list[tuple[dict, np.ndarray]] = []
    taken: list[np.ndarray] = []
    predict, sample_action = model.policy.predict, model._sample_action

    def spy_predict(observation, state=None, episode_start=None, deterministic=False):
        actions, new_state = predict(observation, state, episode_start, deterministic)
        predicted.append((observation, actions))
        return actions, new_state

    def spy_sample_action(*args, **kwargs):
        actions, buffer_actions = sample_action(*args, **kwargs)
        taken.append(actions)
        return actions, buffer_actions

    model.policy.predict = spy_predict  # type: ignore[method-assign]
    model._sample_action = spy_sample_action  # type: ignore[method-assign]
    with pytest.warns(UserWarning, match="no gradient step"):
        model.learn(TINY["learning_starts"])
    policy_actions = np.concatenate([actions for _, actions in predicted])
    np.testing.assert_equal(len(policy_actions), TINY["learning_starts"])
    if initial_actions == "prior_policy":  # the policy's own actions, from observations that hide every transition
        np.testing.assert_allclose(np.concatenate(taken), policy_actions, atol=1e-6)
        assert all(obs[NEW_TASK_KEY].all() and not obs[TRANSITION_KEY].any() for obs, _ in predicted)
    else:
        assert not np.allclose(np.concatenate(taken), policy_actions)
        assert not all(obs[NEW_TASK_KEY].all() for obs, _ in predicted)


def test_actor_l2_penalty_enters_the_actor_loss_only(tiny_elue):
    """The authors' L2 terms on pi2's Gaussian: linear in their coefficient, nothing else in the update changes."""
    logs = {}
    for coef in (0.0, 1.0, 2.0):
        model = tiny_elue(actor_l2_coef=coef)
        with pytest.warns(UserWarning, match="no gradient step"):
            model.learn(TINY["learning_starts"])  # the same seed: the same weights and data for every coef
        flat, beliefs = fixed_batch(model)
        logs[coef] = new_train_logs()
        th.manual_seed(0)
        model.update_networks(flat, beliefs, logs[coef])
    actor = {coef: float(th.stack(log["actor_loss"]).sum()) for coef, log in logs.items()}
    penalty = actor[1.0] - actor[0.0]
    assert penalty > 0 and actor[2.0] - actor[0.0] == pytest.approx(2 * penalty, rel=1e-4)
    for key in ("q_loss", "v_loss"):
        assert th.equal(th.stack(logs[1.0][key]), th.stack(logs[0.0][key])), key


def test_bad_arguments_say_what_is_wrong(tiny_elue):
    with pytest.raises(ValueError, match="max_context"):
        tiny_elue(max_context=0)
    with pytest.raises(ValueError, match="bottleneck_coef"):
        tiny_elue(bottleneck_coef={"pi": 0.1})
    with pytest.raises(ValueError, match="embedding_reduction"):
        tiny_elue(embedding_reduction="median")
    with pytest.raises(ValueError, match="context_sizes must be one of"):
        tiny_elue(context_sizes="full")
    with pytest.raises(ValueError, match="context_source must be one of"):
        tiny_elue(context_source="episodes")
    with pytest.raises(ValueError, match="initial_actions must be one of"):
        tiny_elue(initial_actions="random")
    with pytest.raises(ValueError, match="rl_beliefs must be one of"):
        tiny_elue(rl_beliefs="online")
    for online, rl_beliefs in itertools.product(
        ({"online_belief_window": True}, {"online_belief_limit": None}), ("history", "mixed")
    ):
        with pytest.raises(ValueError, match=f"rl_beliefs='{rl_beliefs}' trains on the online belief fixed"):
            tiny_elue(rl_beliefs=rl_beliefs, policy_kwargs={**TINY["policy_kwargs"], **online})
    with pytest.raises(ValueError, match="net_arch as a dict"):
        tiny_elue(policy_kwargs={**TINY["policy_kwargs"], "net_arch": {"pi": [8]}})


def test_action_entropy_beside_the_bottleneck_is_learned_saved_and_checked(tiny_elue, tmp_path):
    model = tiny_elue(action_ent_coef="auto_0.5")
    model.learn(150)
    learned = float(model.log_action_ent_coef.detach().exp())
    assert learned != pytest.approx(0.5), "'auto' tunes alpha towards the target entropy"
    model.save(tmp_path / "elue")
    loaded = ELUE.load(tmp_path / "elue")
    assert float(loaded.log_action_ent_coef.detach().exp()) == pytest.approx(learned)
    assert loaded.action_ent_coef_optimizer.state_dict()["state"], "alpha's optimizer state is restored too"
    with pytest.raises(ValueError, match="cannot both be set"):
        tiny_elue(action_ent_coef=0.1, ent_coef=0.1)
    with pytest.raises(ValueError, match="must be None, a float"):
        tiny_elue(action_ent_coef="learned")


def test_target_entropy_sets_where_the_learned_alpha_goes(tiny_elue, tmp_path):
    default = tiny_elue(action_ent_coef="auto_0.5")
    assert default.target_action_entropy == -float(default.action_space.shape[0]), "'auto' is SB3's -dim(A)"
    alphas = {}
    for target in (-100.0, 100.0):
        model = tiny_elue(action_ent_coef="auto_0.5", target_entropy=target)
        model.learn(150)
        alphas[target] = float(model.log_action_ent_coef.detach().exp())
    assert alphas[-100.0] < 0.5 < alphas[100.0], "alpha falls under an unreachably low target, rises under a high one"
    model.save(tmp_path / "elue")
    assert ELUE.load(tmp_path / "elue").target_action_entropy == 100.0
    with pytest.raises(ValueError, match="target_entropy must be 'auto' or a float"):
        tiny_elue(action_ent_coef="auto", target_entropy="low")
    with pytest.raises(ValueError, match="target_entropy must be 'auto' or a float"):
        tiny_elue(target_entropy="low")


def test_ent_coef_lr_sets_how_fast_the_learned_alpha_moves(tiny_elue, tmp_path):
    moved = {}
    for lr in (None, 3e-2):
        model = tiny_elue(action_ent_coef="auto_0.5", target_entropy=-100.0, ent_coef_lr=lr)
        model.learn(150)
        moved[lr] = 0.5 - float(model.log_action_ent_coef.detach().exp())
    assert 0 < moved[None] < moved[3e-2], "the same updates under the same target move alpha farther at a larger lr"
    assert model.action_ent_coef_optimizer.param_groups[0]["lr"] == 3e-2, "the schedule does not overwrite it"
    model.save(tmp_path / "elue")
    loaded = ELUE.load(tmp_path / "elue")
    assert loaded.ent_coef_lr == 3e-2 and loaded.action_ent_coef_optimizer.param_groups[0]["lr"] == 3e-2
    with pytest.raises(ValueError, match="ent_coef_lr must be a positive float or None"):
        tiny_elue(action_ent_coef="auto", ent_coef_lr=0.0)


def test_learned_sac_entropy_replaces_the_bottleneck(tiny_elue, tmp_path):
    model = tiny_elue(ent_coef="auto_0.5")
    assert not model.actor.net.use_bottleneck and model.betas == {"pi": 0.0, "qf": 0.0, "vf": 0.0}
    model.learn(150)
    learned = float(model.log_action_ent_coef.detach().exp())
    assert learned != pytest.approx(0.5), "'auto' tunes alpha towards the target entropy"
    model.save(tmp_path / "elue")
    assert float(ELUE.load(tmp_path / "elue").log_action_ent_coef.detach().exp()) == pytest.approx(learned)
    with pytest.raises(ValueError, match="ent_coef must be None, a float"):
        tiny_elue(ent_coef="learned")


def test_an_actor_pinned_at_the_action_bounds_is_logged(tiny_elue):
    """train/action_saturation: the share of the deterministic policy's actions within 1 % of a bound."""
    model = tiny_elue()
    model.learn(100)
    model.train(1, model.batch_size)
    assert "train/action_saturation" in model.logger.name_to_value
    assert model.logger.name_to_value["train/action_saturation"] < 0.5
    last = [module for module in model.actor.net.head.modules() if isinstance(module, th.nn.Linear)][-1]
    with th.no_grad():  # every pre-tanh mean at 20: tanh(20) is 1 to float precision
        last.weight.zero_()
        last.bias[: model.action_space.shape[0]] = 20.0
    model.train(1, model.batch_size)
    assert model.logger.name_to_value["train/action_saturation"] == 1.0


def test_action_log_std_min_puts_a_floor_under_pi2s_noise(tiny_elue, tmp_path):
    model = tiny_elue(policy_kwargs={**TINY["policy_kwargs"], "action_log_std_min": -1.0})
    last = [module for module in model.actor.net.head.modules() if isinstance(module, th.nn.Linear)][-1]
    with th.no_grad():  # every pre-tanh log-std at -10: far below the floor
        last.bias[model.action_space.shape[0] :] = -10.0
    model.learn(100)
    model.train(1, model.batch_size)
    assert model.logger.name_to_value["train/action_log_std"] == pytest.approx(-1.0), "clamped at the floor"
    model.save(tmp_path / "elue")
    assert ELUE.load(tmp_path / "elue").actor.log_std_min == -1.0
    default = tiny_elue()
    default.learn(100)
    default.train(1, default.batch_size)
    assert default.actor.log_std_min == -20.0 and "train/action_log_std" in default.logger.name_to_value
    with pytest.raises(ValueError, match=r"action_log_std_min must lie in \[-20.0, 2.0\)"):
        tiny_elue(policy_kwargs={**TINY["policy_kwargs"], "action_log_std_min": 3.0})

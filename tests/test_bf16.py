"""
Mixed precision (``ELUE(autocast="bf16")``): on a fixed batch the losses and gradients of the RL update (its
beliefs included) agree with fp32 to bf16 tolerance, the embedding step stays fp32; a model learns, saves and loads
with the option.
"""

import warnings

import numpy as np
import pytest
import torch as th
from test_fused_update import fixed_batch
from tiny import TINY

from sb3_elue import ELUE
from sb3_elue.common import precision
from sb3_elue.common.train_logs import new_train_logs

# bf16 keeps 8 significant bits: its unit roundoff is 2^-8, and a few layers of matmuls compound it
BF16_EPS = 2.0**-8


def gradients(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {name: p.grad.clone() for name, p in module.named_parameters() if p.grad is not None}


def assert_bf16_close(bf16: dict[str, th.Tensor], fp32: dict[str, th.Tensor]) -> None:
    """Each gradient points the same way (cosine > 0.99) and all of them together are within 10 roundoffs."""
    assert bf16.keys() == fp32.keys() and fp32
    for name, grad in fp32.items():
        if grad.norm() > 0:
            cosine = th.nn.functional.cosine_similarity(bf16[name].flatten(), grad.flatten(), dim=0)
            assert cosine > 0.99, name
    every_bf16, every_fp32 = (th.cat([g.flatten() for g in grads.values()]) for grads in (bf16, fp32))
    assert (every_bf16 - every_fp32).norm() / every_fp32.norm() < 10 * BF16_EPS


@pytest.mark.parametrize("width", [32, 256])
def test_losses_and_gradients_agree_with_fp32(tiny_elue, width):
    policy_kwargs = {**TINY["policy_kwargs"], "net_arch": [width, width]}
    fp32, bf16 = (tiny_elue(autocast=autocast, policy_kwargs=policy_kwargs) for autocast in (None, "bf16"))
    for model in (fp32, bf16):
        with pytest.warns(UserWarning, match="no gradient step"):
            model.learn(TINY["learning_starts"])  # the same seed: the same weights and data
    flat, beliefs = fixed_batch(fp32)
    results = []
    for model in (fp32, bf16):
        logs = new_train_logs()
        th.manual_seed(0)
        model.update_networks(flat, beliefs, logs)
        rl_gradients = gradients(model.policy)
        np.random.seed(0)
        th.manual_seed(0)
        tasks = model.replay_buffer.task_ids()[:2]
        beliefs_of_rl_step = model._training_beliefs(tasks, model.replay_buffer.sample_tasks(tasks, 16))
        np.random.seed(0)
        th.manual_seed(0)
        model._embedding_step(logs)
        results.append((logs, rl_gradients, gradients(model.policy.embedding), beliefs_of_rl_step))
    (fp32_logs, fp32_rl, fp32_embedding, fp32_beliefs), (bf16_logs, bf16_rl, bf16_embedding, bf16_beliefs) = results

    assert fp32_logs.keys() == bf16_logs.keys()
    for key in fp32_logs:
        th.testing.assert_close(th.stack(bf16_logs[key]), th.stack(fp32_logs[key]), rtol=2 * BF16_EPS, atol=1e-3, msg=key)
    assert_bf16_close(bf16_rl, fp32_rl)
    for bf16_belief, fp32_belief in zip(bf16_beliefs, fp32_beliefs, strict=True):
        assert bf16_belief.dtype == th.float32
        th.testing.assert_close(bf16_belief, fp32_belief, rtol=4 * BF16_EPS, atol=4 * BF16_EPS)
    # the embedding step stays fp32 (ELUE._embedding_step says why): the same gradients
    assert bf16_embedding.keys() == fp32_embedding.keys()
    for name, grad in fp32_embedding.items():
        assert th.equal(bf16_embedding[name], grad), name
    assert all(p.dtype == th.float32 for p in bf16.policy.parameters()), "fp32 master weights"


def test_learns_saves_and_loads_with_the_option(tiny_elue, tmp_path):
    model = tiny_elue(autocast="bf16")
    model.learn(TINY["learning_starts"] + 20)
    assert model._n_updates == 20 and all(th.isfinite(p).all() for p in model.policy.parameters())
    model.save(tmp_path / "bf16")
    loaded = ELUE.load(tmp_path / "bf16", env=model.get_env())
    assert loaded.autocast == "bf16"
    for name, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[name]), name
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded._n_updates == 30


@pytest.mark.parametrize("value", ["fp16", "bfloat16", True])
def test_a_bad_value_says_which_are_accepted(tiny_elue, value):
    with pytest.raises(ValueError, match=r"autocast must be None .* \['bf16'\]"):
        tiny_elue(autocast=value)


@pytest.mark.parametrize("ratio, warns", [(20.0, True), (0.3, False)])
def test_warns_where_the_cpu_emulates_bf16(tiny_elue, monkeypatch, tmp_path, ratio, warns):
    """Where a bf16 matmul is much slower than fp32's (no AVX512-BF16 / AMX), the constructor and load say so."""
    monkeypatch.setattr(precision, "cpu_matmul_time_ratio", lambda dtype: ratio)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = tiny_elue(autocast="bf16")
        tiny_elue(autocast=None)
        model.save(tmp_path / "bf16")
        ELUE.load(tmp_path / "bf16", env=model.get_env())
    slow = [w for w in caught if "times as long as in fp32" in str(w.message)]
    assert len(slow) == (2 if warns else 0)
    if warns:
        assert "autocast=None" in str(slow[0].message) and "20 times" in str(slow[0].message)


def test_the_cpu_probe_measures_a_positive_ratio_without_touching_the_global_random_stream():
    th.manual_seed(0)
    expected = th.rand(3)
    th.manual_seed(0)
    precision.cpu_matmul_time_ratio.cache_clear()
    ratio = precision.cpu_matmul_time_ratio(th.bfloat16)
    assert np.isfinite(ratio) and ratio > 0
    assert th.equal(th.rand(3), expected)

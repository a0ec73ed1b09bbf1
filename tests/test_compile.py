"""
``ELUE(compile_update=True)``: the RL losses and the embedding loss under ``torch.compile`` compute the eager update
to float rounding on a fixed batch (losses, gradients, the parameters after two Adam steps); a compiled model
learns, saves (without its compiled functions) and loads. With torch's default backend, inductor (what users get),
when ``SB3_ELUE_TEST_INDUCTOR=1`` (a minute or two of compiling on a cold cache), else with ``aot_eager``: the same
captured graphs and compiled backward, run by eager kernels.
"""

import os

import numpy as np
import pytest
import torch as th
from test_bf16 import gradients
from test_fused_update import fixed_batch
from tiny import TINY

from sb3_elue import ELUE
from sb3_elue.common import meta_algorithm
from sb3_elue.common.train_logs import new_train_logs


@pytest.mark.parametrize(
    "backend",
    [
        "aot_eager",
        pytest.param(
            "inductor",
            marks=pytest.mark.skipif(
                not os.environ.get("SB3_ELUE_TEST_INDUCTOR"),
                reason="inductor compiles for a minute or two on a cold cache; SB3_ELUE_TEST_INDUCTOR=1 runs it",
            ),
        ),
    ],
)
def test_compiled_update_equals_the_eager_update_and_the_model_saves_and_loads(backend, tiny_elue, tmp_path, monkeypatch):
    monkeypatch.setattr(meta_algorithm, "COMPILE_BACKEND", backend)
    eager, compiled = (tiny_elue(compile_update=flag) for flag in (False, True))
    for model in (eager, compiled):
        with pytest.warns(UserWarning, match="no gradient step"):
            model.learn(TINY["learning_starts"])  # the same seed: the same weights and data
    flat, beliefs = fixed_batch(eager)  # TINY's batch size: training's shape, compiled once
    results = []
    for model in (eager, compiled):
        logs = new_train_logs()
        for seed in (0, 1):  # the second update steps Adam with the state the first one made
            th.manual_seed(seed)
            model.update_networks(flat, beliefs, logs)
        rl_gradients = gradients(model.policy)
        for seed in (0, 1):  # two context sizes, one compiled embedding loss (symbolic shapes)
            np.random.seed(seed)
            th.manual_seed(seed)
            model._embedding_step(logs)
        results.append((logs, rl_gradients, gradients(model.policy.embedding), model.policy.state_dict()))
    (eager_logs, eager_rl, eager_embedding, eager_params), (logs, rl, embedding, params) = results

    assert set(compiled._compiled_functions) == {"update_losses", "embedding_loss"}
    assert eager_logs.keys() == logs.keys()
    for key in eager_logs:
        th.testing.assert_close(th.stack(logs[key]), th.stack(eager_logs[key]), rtol=1e-4, atol=1e-5, msg=key)
    for eager_grads, grads in ((eager_rl, rl), (eager_embedding, embedding)):
        assert eager_grads.keys() == grads.keys() and grads
        for name, grad in eager_grads.items():
            th.testing.assert_close(grads[name], grad, rtol=1e-4, atol=1e-5, msg=name)
    for name, value in eager_params.items():
        th.testing.assert_close(params[name], value, rtol=1e-4, atol=1e-5, msg=name)

    compiled.learn(10, reset_num_timesteps=False)
    assert compiled._n_updates == 10 and all(th.isfinite(p).all() for p in compiled.policy.parameters())
    compiled.save(tmp_path / "compiled")
    loaded = ELUE.load(tmp_path / "compiled", env=compiled.get_env())
    assert loaded.compile_update and "_compiled_functions" not in loaded.__dict__  # compiled afresh when it trains
    for name, value in compiled.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[name]), name


def test_a_bad_value_is_refused(tiny_elue):
    with pytest.raises(TypeError, match="compile_update must be True or False"):
        tiny_elue(compile_update="yes")

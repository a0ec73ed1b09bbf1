"""
The meta-test protocol for the baselines that see a ``Box`` observation (RL2, the Oracle): ``evaluate_meta`` itself,
the protocol that scores ELUE and PEARL.

It works for a :class:`~sb3_elue.baselines.rl2.TrialEnv` (a trial is one SB3 episode: a recurrent policy's state is
carried over the trial and reset at its start; the episode index comes from the MetaTaskEnv's
``info["episode_in_task"]``) and for a :class:`~sb3_elue.baselines.oracle.TaskObservedEnv` (an episode per inner
episode; the state, unused by an MLP policy, is carried as for ELUE).

    evaluate_trials(model, make_rl2_vec_env(env_id, n_envs=1, split="test"), n_tasks, episodes_per_task, seed=seed)
"""

from sb3_elue.common.evaluation import evaluate_meta

evaluate_trials = evaluate_meta

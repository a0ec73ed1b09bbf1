# RL2 (Duan et al. 2016) as a configuration of sb3-contrib's RecurrentPPO (the zoo's `ppo_lstm`), keyed by env id:
#   python -m sb3_elue.zoo train --algo ppo_lstm --env sb3_elue/PointGoal-v0   (the default -conf of ppo_lstm on sb3_elue/ ids)
# (sb3_elue.zoo registers the sb3_elue/ ids and makes the eval env use the test split.)
# The zoo applies `env_wrapper` to each env after its Monitor (SB3's make_vec_env): TrialEnv turns a trial of
# `episodes_per_task` episodes into one recurrent episode with [state, previous action, previous reward, done flag]
# as observation (sb3_elue/baselines/rl2.py). Consequences of that order: the zoo's monitor.csv and ep_rew_mean are
# per INNER episode, and its EvalCallback (evaluate_policy, which reads Monitor's info at the trial's end) reports the
# LAST inner episode's return. The first/third-episode protocol is sb3_elue.baselines.evaluate_trials, as
# benchmarks/sample_efficiency.py runs it. The values are sb3_elue.baselines.rl2's RL2_*_HYPERPARAMS
# (tests/test_baselines.py checks that they agree).

# Any other family (150-step episodes: a trial of 3 is 450 steps, one per env and rollout); our choice.
default:
  n_timesteps: !!float 2e6
  policy: MlpLstmPolicy
  n_envs: 8
  env_wrapper: sb3_elue.baselines.rl2.TrialEnv
  env_kwargs:
    episodes_per_task: 3  # trials as long as the meta-test protocol's (first to third episode)
  n_steps: 450
  batch_size: 450
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  policy_kwargs: "dict(net_arch=[256, 256], lstm_hidden_size=256, enable_critic_lstm=True)"

# PEARL's point robot: 8 envs x 120 steps = 2 trials of 3 x 20 steps per env and rollout. gamma 0.99, not ELUE's 0.9:
# what exploring in episode 1 is worth shows up in episodes 2 and 3, up to 60 steps later.
sb3_elue/PointGoal-v0:
  n_timesteps: 50000
  policy: MlpLstmPolicy
  n_envs: 8
  env_wrapper: sb3_elue.baselines.rl2.TrialEnv
  env_kwargs:
    episodes_per_task: 3
  n_steps: 120
  batch_size: 240
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.0
  policy_kwargs: "dict(net_arch=[64, 64], lstm_hidden_size=64, enable_critic_lstm=True)"

# ELUE hyperparameters in RL Zoo's format, keyed by env id:
#   python -m sb3_elue.zoo train --algo elue --env sb3_elue/ML1-reach-v3   (this file is the default -conf of --algo elue)
# Values are the authors' public configuration (docs/algorithm.md, "Defaults and where they come from") unless a
# comment says "our choice". Every key is documented in docs/zoo.md. Keys the zoo does not consume (policy, learning_rate, ...)
# are ELUE's constructor arguments; env_kwargs go to the env factory (gym.make).

# The paper's ML1 setting; the zoo's fallback for any env id not listed here (e.g. the other 44 ML1 tasks, whose
# factory already defaults to 20 train tasks, or your own MetaTaskEnv). The belief training (rl_beliefs,
# embedding_context_source, embedding_target) and actor_l2_coef are not listed: every entry gets the constructor's
# defaults (ours, measured: docs/algorithm.md, "Defaults and where they come from") unless it says otherwise.
default: &ml1
  n_timesteps: !!float 3e6  # the paper's ML1 curves run to about 3 million steps
  policy: BeliefPolicy
  learning_rate: !!float 3e-4
  buffer_size: 1000000  # per task ring (MultiTaskReplayBuffer); our choice, as SAC's
  learning_starts: 10000  # our choice: random actions for about 33 trials of 300 steps, most of the 20 tasks
  batch_size: 256
  meta_batch_size: 16  # our choice (as PEARL): 16 tasks x 16 transitions per RL step
  # The authors' update ratio (2,000 gradient steps per 6,400 env steps, about 0.31), at which every ML1 figure of
  # docs/benchmarks.md is measured; at SB3's 1 reach-v3 scored lower at 50k (one seed: 449 against 663)
  train_freq: 3
  tau: 0.005
  gamma: 0.99
  reward_scale: 5.0
  max_context: 64
  # our choice, measured (docs/algorithm.md, "The embedding loss against the diagnostics"): the authors' code's
  # mean reduction with a KL weight of 0.1 gives a calibrated belief that separates tasks; the paper's sum with 1
  # gives over-confident noise on Meta-World's 39-dim states
  embedding_reduction: mean
  kl_weight: 0.1
  bottleneck_coef: 0.01
  initial_embedding_steps: 500
  embedding_train_freq: 2  # one embedding step per two RL steps
  # f and g hidden 300 (the authors), read as one hidden layer each, as BeliefPolicy's default (docs/algorithm.md).
  # The bottleneck follows layer 2 of pi, Q and V (the authors use 2 or 3).
  policy_kwargs: "dict(net_arch=[256, 256, 256], latent_dim=5, representation_dim=32,
    encoder_arch=dict(f=[300], g=[300]), decoder_arch=[300, 300], bottleneck_layer=2)"
  # The zoo's monitor.csv gets the success flag and the task of each episode
  monitor_kwargs: "dict(info_keywords=('is_success', 'task_id'))"

# The six ML1 tasks of the paper (Meta-World v3 names; the paper's "basket-ball" is basketball-v3)
sb3_elue/ML1-basketball-v3: &ml1-task
  <<: *ml1
  env_kwargs:
    num_tasks: 20  # the paper's 20 train tasks per run (the test split has 50; its factory takes the first 20)
  # The belief training and L2 are the constructor's defaults (in-trial belief training, the authors' L2 on pi2's
  # Gaussian), chosen on these entries first (docs/benchmarks.md, "To 100k: the combination with L2": reach-v3 858
  # +/- 123 against the paper's belief training's 734 +/- 100 at 100k, window-open success 0.79 against 0.70)
sb3_elue/ML1-dial-turn-v3:
  <<: *ml1-task
sb3_elue/ML1-pick-place-v3:
  <<: *ml1-task
sb3_elue/ML1-reach-v3:
  <<: *ml1-task
sb3_elue/ML1-sweep-into-v3:
  <<: *ml1-task
sb3_elue/ML1-window-open-v3:
  <<: *ml1-task

sb3_elue/ML10:
  <<: *ml1
  n_timesteps: !!float 2.5e7  # the paper meta-tests ML10 networks after 25 million steps
  env_kwargs:
    num_tasks: 40  # the paper's 40 train tasks, spread evenly over the 10 train classes
  learning_starts: 20000  # our choice: twice ML1's, for twice the tasks
  max_context: 128
  kl_weight: 0.1
  # bottleneck_coef: ML1's 0.01 (no value published for ML10)
  policy_kwargs: "dict(net_arch=[256, 256, 256], latent_dim=15, representation_dim=32,
    encoder_arch=dict(f=[300], g=[300]), decoder_arch=[300, 300], bottleneck_layer=2)"

# PEARL's point robot (small networks, PEARL's gamma 0.9), which learns in minutes on 2 CPU cores; the demo, the
# tests and the benchmarks read this entry (sb3_elue.demo.POINT_GOAL_HYPERPARAMS).
sb3_elue/PointGoal-v0: &point
  <<: *ml1
  n_timesteps: 10000  # our choice: the learning check of docs/benchmarks.md
  learning_rate: !!float 1e-3
  learning_starts: 800
  initial_embedding_steps: 200
  gamma: 0.9
  batch_size: 128
  meta_batch_size: 8
  train_freq: 1  # measured at SB3's one update per step (the ML1 ratio above is the authors' for Meta-World)
  max_context: 20
  policy_kwargs: "dict(net_arch=[64, 64], encoder_arch=dict(f=[64], g=[64]), decoder_arch=[64, 64],
    representation_dim=16)"
  # our choice, measured (docs/benchmarks.md, "What the belief gives pi"): with 200 train goals (below) in place of
  # PEARL's 40 the belief codes the goal instead of labelling 40 tasks, and the in-trial belief training (the
  # constructor's default) pays once it does (first episode at 20k -6.9 +/- 0.3 against -11.5 +/- 2.3 with the
  # paper's belief training and 40 goals)
  actor_l2_coef: 0.0  # measured without the authors' L2 (the constructor's default is 1e-3)
  env_kwargs:
    num_train_tasks: 200  # the test split is drawn after the train split: meta-test with the same num_train_tasks

# The cheap dynamics-only family (actions rotated per task, 25-step episodes): PointGoal's settings, a context of
# one episode.
sb3_elue/PointRotation-v0:
  <<: *point
  max_context: 25
  # our choice, measured (docs/benchmarks.md, "PointRotation's zoo entry with pi2's learned action entropy"): first
  # episode at 10k -6.6 against -7.2 without it, 5 seeds, ahead or level in each; PointGoal's entry loses with it
  action_ent_coef: auto

# PEARL's MuJoCo task families with the paper's 150-step episodes, all train tasks of each (40 drawn velocities or
# directions, Ant's two); no published ELUE budget: our choices.
sb3_elue/HalfCheetahVel-v0:
  <<: *ml1
  n_timesteps: !!float 2e6  # our choice
sb3_elue/AntFwdBack-v0:
  <<: *ml1
  n_timesteps: !!float 2e6  # our choice
sb3_elue/HumanoidDir-v0:
  <<: *ml1
  n_timesteps: !!float 5e6  # our choice

# PEARL's dynamics-only families (the same reward for every task, the body's parameters scaled per task). Our
# choice, measured on HopperRandParams (docs/benchmarks.md, "Which part of the RL core costs Hopper"): SAC's RL
# settings in place of ML1's, one update per step from step 100, SAC's entropy in place of the bottleneck, reward
# scale 1, no L2, two hidden layers: first episode at 10k 222 +/- 8 against 155 +/- 36 at the constructor defaults
# (3 seeds, every seed ahead); ML1's 10,000 random steps would still be acting at random there. The belief is worth
# little on Hopper by 10k (+9 over its prior).
sb3_elue/HopperRandParams-v0: &rand-params
  <<: *ml1
  n_timesteps: !!float 1e6  # our choice: no published ELUE budget (ELUE measured to 10k)
  learning_starts: 100
  train_freq: 1
  ent_coef: auto
  reward_scale: 1.0
  actor_l2_coef: 0.0
  policy_kwargs: "dict(net_arch=[256, 256], latent_dim=5, representation_dim=32,
    encoder_arch=dict(f=[300], g=[300]), decoder_arch=[300, 300], bottleneck_layer=2)"
# Hopper's entry; on Walker2d at 10k no agent is told from standing still (docs/benchmarks.md, "Walker2dRandParams at 10k")
sb3_elue/Walker2dRandParams-v0:
  <<: *rand-params

# PEARL (the baseline) hyperparameters in RL Zoo's format, keyed by env id:
#   python -m sb3_elue.zoo train --algo pearl --env sb3_elue/ML1-reach-v3   (this file is the default -conf of --algo pearl)
# Values are PEARL's public configuration (katerakelly/oyster configs/default.py; docs/algorithm.md, section "PEARL")
# unless a comment says "our choice". Keys the zoo does not consume are PEARL's constructor arguments; env_kwargs go
# to the env factory (gym.make).

# PEARL's defaults; the zoo's fallback for any env id not listed here.
default: &pearl
  n_timesteps: !!float 3e6  # our choice: ELUE's ML1 budget
  policy: PEARLPolicy
  learning_rate: !!float 3e-4  # policy_lr, qf_lr, vf_lr, context_lr
  buffer_size: 1000000  # per task ring (PEARL's replay_buffer_size)
  learning_starts: 10000  # our choice (ELUE's): random actions; PEARL collects 2000 steps per task with z ~ prior
  batch_size: 4096  # PEARL's 256 transitions per task times its meta_batch 16
  meta_batch_size: 16
  tau: 0.005
  gamma: 0.99
  train_freq: 2  # PEARL's ratio: num_train_steps_per_itr 2000 for 5 tasks x 800 collected steps
  reward_scale: 5.0
  kl_weight: 0.1  # kl_lambda
  context_size: 64  # embedding_batch_size
  context_buffer_size: 400  # num_steps_prior: the encoder's buffer holds each task's last collection round
  # net_size 300 (three hidden layers of pi, Q and V), the encoder's three layers of 200, latent_size 5
  policy_kwargs: "dict(net_arch=[300, 300, 300], encoder_arch=[200, 200, 200], latent_dim=5)"
  monitor_kwargs: "dict(info_keywords=('is_success', 'task_id'))"

# The six ML1 tasks of the ELUE paper, 20 train tasks each (as zoo_configs/elue.yml)
sb3_elue/ML1-basketball-v3: &ml1-task
  <<: *pearl
  env_kwargs:
    num_tasks: 20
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
  <<: *pearl
  n_timesteps: !!float 2.5e7  # the ELUE paper meta-tests PEARL's ML10 networks after 25 million steps
  env_kwargs:
    num_tasks: 40
  learning_starts: 20000  # our choice (ELUE's ML10 value)

# PEARL's point robot (small networks, PEARL's gamma 0.9), which learns in minutes on 2 CPU cores; the tests and the
# benchmarks read this entry (sb3_elue.demo.PEARL_POINT_GOAL_HYPERPARAMS).
sb3_elue/PointGoal-v0:
  <<: *pearl
  n_timesteps: 20000  # our choice
  learning_rate: !!float 1e-3
  learning_starts: 800
  gamma: 0.9
  batch_size: 128
  meta_batch_size: 8
  train_freq: 1
  context_size: 20
  context_buffer_size: 100
  reward_scale: 20.0  # our choice; PEARL's point robot uses 100
  policy_kwargs: "dict(net_arch=[64, 64], encoder_arch=[64, 64])"

# PEARL's MuJoCo families (its own benchmarks), the ELUE paper's 150-step episodes; budgets are our choices.
sb3_elue/HalfCheetahVel-v0:
  <<: *pearl
  n_timesteps: !!float 2e6
sb3_elue/AntFwdBack-v0:
  <<: *pearl
  n_timesteps: !!float 2e6
sb3_elue/HumanoidDir-v0:
  <<: *pearl
  n_timesteps: !!float 5e6

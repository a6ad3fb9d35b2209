teacher: oracle
config:
  rounds: 5
  runs_per_round: 256
  hard_share: 0.25
  beta0: 0.5
  epochs: 10
  batch_size: 4096
  learning_rate: 0.001
  history: 2
  net_arch:
  - 128
  - 128
  holdout_runs: 64
teacher_params:
  k: 4.10381
  kp: 3.00209
  kd: 13.8884
  c_E: 1.32627
rounds:
- round: 0
  beta: 1.0
  pairs: 102107
  loss: 0.48812
  holdout_agreement: 0.83632
  on_policy_agreement: null
  wall_s: 744.0
- round: 1
  beta: 0.5
  pairs: 188532
  loss: 0.40058
  holdout_agreement: 0.86465
  on_policy_agreement: 0.45496
  wall_s: 1558.6
- round: 2
  beta: 0.25
  pairs: 279854
  loss: 0.50419
  holdout_agreement: 0.86595
  on_policy_agreement: 0.54829
  wall_s: 2490.1
- round: 3
  beta: 0.125
  pairs: 375039
  loss: 0.56162
  holdout_agreement: 0.86556
  on_policy_agreement: 0.58726
  wall_s: 3128.5
- round: 4
  beta: 0.0625
  pairs: 469846
  loss: 0.61702
  holdout_agreement: 0.86467
  on_policy_agreement: 0.61151
  wall_s: 3890.9
- round: 5
  beta: 0.03125
  pairs: 553582
  loss: 0.63248
  holdout_agreement: 0.86158
  on_policy_agreement: 0.66313
  wall_s: 3978.5
wall_s: 3978.5

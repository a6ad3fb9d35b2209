teacher: oracle
config:
  rounds: 5
  runs_per_round: 256
  hard_share: 0.25
  dry_share: 0.0
  beta0: 0.5
  epochs: 10
  batch_size: 4096
  learning_rate: 0.001
  history: 2
  net_arch:
  - 128
  - 128
  holdout_runs: 64
  policy: axle_shared
  effects: []
  p_effect: 0.5
teacher_params:
  k: 4.19255
  kp: 4.47461
  kd: 11.4827
  c_E: 4.66685
  v_cap_kmh: 22.5
  r_ref: 0.3
rounds:
- round: 0
  beta: 1.0
  pairs: 97302
  loss: 0.39268
  holdout_agreement: 0.8645
  on_policy_agreement: null
  wall_s: 16.3
- round: 1
  beta: 0.5
  pairs: 180215
  loss: 0.46802
  holdout_agreement: 0.8867
  on_policy_agreement: 0.43733
  wall_s: 47.0
- round: 2
  beta: 0.25
  pairs: 267817
  loss: 0.51274
  holdout_agreement: 0.89137
  on_policy_agreement: 0.58271
  wall_s: 88.4
- round: 3
  beta: 0.125
  pairs: 355395
  loss: 0.56683
  holdout_agreement: 0.89038
  on_policy_agreement: 0.62121
  wall_s: 138.5
- round: 4
  beta: 0.0625
  pairs: 442212
  loss: 0.59105
  holdout_agreement: 0.88616
  on_policy_agreement: 0.6607
  wall_s: 199.3
- round: 5
  beta: 0.03125
  pairs: 525951
  loss: 0.60192
  holdout_agreement: 0.88315
  on_policy_agreement: 0.69385
  wall_s: 269.8
wall_s: 269.8

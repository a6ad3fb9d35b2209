teacher: oracle
config:
  rounds: 3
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
- round: 6
  beta: 0.015625
  pairs: 93038
  loss: 0.66989
  holdout_agreement: 0.79919
  on_policy_agreement: 0.69476
  wall_s: 19.1
- round: 7
  beta: 0.0078125
  pairs: 177446
  loss: 0.64385
  holdout_agreement: 0.76801
  on_policy_agreement: 0.69069
  wall_s: 47.6
- round: 8
  beta: 0.00390625
  pairs: 266296
  loss: 0.65458
  holdout_agreement: 0.76709
  on_policy_agreement: 0.69739
  wall_s: 86.9
wall_s: 87.0

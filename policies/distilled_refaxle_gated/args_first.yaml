recipe: distill
teacher: oracle
seed: 1
out: runs/d11
init: null
teacher_set:
  v_cap_kmh: 22.5
  r_ref: 0.3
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

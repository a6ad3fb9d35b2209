recipe: distill
teacher: oracle
seed: 1
out: /tmp/runs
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

env_id: wsp/Coach-v0
algo: ppo
policy: AxleSharedPolicy
n_envs: 8
normalize: true
env_kwargs:
  history: 2
policy_kwargs:
  hidden:
  - 128
  - 128

env_id: wsp/Coach-v0
algo: ppo
policy: MlpPolicy
n_envs: 8
normalize: true
env_kwargs:
  history: 2
policy_kwargs:
  net_arch:
  - 128
  - 128

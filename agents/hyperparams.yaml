# Hyperparameters for agents/train.py, keyed by env id; `default:` fills what an id leaves out.
# Per algorithm: `policy`, `n_envs`, `n_timesteps` (used when --timesteps is not given),
# `normalize` (VecNormalize of observations; its statistics are saved next to the model),
# `prior_level`/`prior_logit` (start the policy biased to one level, +3: plain braking; see
# agents.train.set_action_prior; SAC's `prior_log_std`: its initial spread),
# `target_entropy_per_axle` (SAC: the entropy target, times the axles), `dither` (SAC: round its
# continuous actions to levels stochastically while training, envs.rl.sb3_vec.Sb3VecEnv),
# `env_kwargs` (passed to the env: conditions, obs_mode, history, reward, ...) and the
# keyword arguments of the SB3 algorithm (`policy_kwargs` may name `net_arch`).
default:
  ppo:
    policy: MlpPolicy
    n_envs: 64
    n_timesteps: 2000000
    normalize: true
    env_kwargs: {history: 2}
    prior_level: 3
    prior_logit: 3.0
    n_steps: 256
    batch_size: 4096
    n_epochs: 10
    learning_rate: 3.0e-4
    gamma: 0.995
    gae_lambda: 0.95
    clip_range: 0.2
    ent_coef: 0.0
    policy_kwargs: {net_arch: [128, 128]}
  sac:
    policy: MlpPolicy
    n_envs: 8
    n_timesteps: 500000
    normalize: true
    env_kwargs: {history: 2}
    prior_level: 3
    prior_log_std: -1.2
    dither: true
    ent_coef: auto_0.001
    target_entropy_per_axle: -3.0
    learning_rate: 3.0e-4
    buffer_size: 1000000
    batch_size: 256
    gamma: 0.995
    tau: 0.005
    learning_starts: 5000
    train_freq: 1
    gradient_steps: 1
    policy_kwargs: {net_arch: [256, 256]}
wsp/Coach-v0: {}
wsp/EmuTrailer-v0: {}

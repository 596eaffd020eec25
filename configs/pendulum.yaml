# Pendulum end to end: `python scripts/train_pendulum.py` (PPO, then 100-episode evaluation)
# and `python scripts/fit_pendulum_surrogate.py` (one LMT per feature view).
seed: 0
env: pendulum
episode_length: 200          # gymnasium's TimeLimit for Pendulum-v1
network:                     # brax PPO networks (tanh-normal policy)
  policy_hidden_layer_sizes: [64, 64]
  value_hidden_layer_sizes: [128, 128, 128]
  activation: swish
ppo:                         # keyword arguments of brax.training.agents.ppo.train
  num_timesteps: 5000000
  num_evals: 10
  num_eval_envs: 128
  deterministic_eval: true
  num_envs: 256
  batch_size: 256
  num_minibatches: 8
  unroll_length: 10
  num_updates_per_batch: 4
  learning_rate: 0.001
  entropy_cost: 0.001
  discounting: 0.95
  gae_lambda: 0.95
  clipping_epsilon: 0.2
  reward_scaling: 0.1
  max_grad_norm: 0.5
  normalize_observations: true
evaluation:
  episodes: 100              # deterministic policy, own jitted rollout in the JAX env
  gymnasium_episodes: 5      # cross-check in gymnasium's Pendulum-v1
  seed: 12345
surrogate:                   # scripts/fit_pendulum_surrogate.py
  views: [xy, theta]
  max_leaves: 220
  rounds: 3
  samples_per_round: 20000
  holdout: 10000
  seed: 0

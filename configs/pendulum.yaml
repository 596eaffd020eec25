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
explain:                     # `lmtcfe explain pendulum [--config configs/pendulum.yaml]`: the embedded defaults
  view: theta                # theta: (θ, θ̇), every point a real state | xy: (cos θ, sin θ, θ̇)
  states: 10000              # on-policy states explained in one call
  mode: change               # change: the smallest change of state after which the torque moves by min_change
                             # | contrast: the paper's "what if" objective | target: "why not Y"
  min_change: 0.5            # N·m: change mode's least change of the torque
  change_direction: either   # either | up | down
  support: data              # data: counterfactuals only where the surrogate saw fitting data | leaf: anywhere in a leaf
  support_margin: 0.0        # feature scales the data support is widened by
  min_support: 1             # leaves of fewer fitting samples are no candidates
  target: null               # target torque(s) N·m; null: each state's own torque + target_shift
  target_shift: 0.5          # N·m (minus where plus would leave ±2 N·m)
  target_tolerance: 0.05     # in output scales, for "target met"
  feasibility: auto          # auto (circle in xy, none in theta) | none | circle (x²+y²=1 at every solver step)
  output_bounds: [-2.0, 2.0] # [lower, upper] N·m on the surrogate at x_cf: the actuator's range; null: unbounded
  num_explanations: 1
  candidates: all            # all | number of leaves from the tree ordering
  alpha: 1.0
  beta: 1.0
  sparsity: 0.0
  correction_rounds: 4       # Gauss-Newton rounds on the black box in each counterfactual's leaf
  target_rounds: auto        # trust-region rounds for counterfactuals the policy does not confirm (auto: 8 in change and target mode)
  seed: 0                    # of the on-policy rollouts
  episode_length: 200
  policy: null               # policy file; null: the shipped one
  surrogate: null            # tree file (FlatTree.save); null: the shipped one of the view
  examples: 3                # explanations printed in words
  figure_states: 6           # panels of figure.png (0: no figure)
  out: lmtcfe_out/pendulum_{view}_{mode}   # results.npz, summary.json, figure.png; null: write nothing

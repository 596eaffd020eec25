# Docking end to end: `python scripts/train_docking.py` (PPO, then evaluation over
# `evaluation.episodes` episodes next to a random policy). Vessel figures: docs/vessel.md.
# Frame: x north, y east (m), heading psi from north towards east (rad), as Fossen's NED.
seed: 0
env: docking
episode_length: 400          # control steps of `harbour.dt` seconds (100 s)
harbour:
  dt: 0.25                   # control step, s
  substeps: 4                # RK4 substeps per control step
  # The basin: a 40 m x 30 m rectangle, quay wall along its north side (x = 40).
  walls:                     # line segments [[x0, y0], [x1, y1]] (m)
    - [[0.0, 0.0], [40.0, 0.0]]
    - [[40.0, 0.0], [40.0, 30.0]]    # the quay
    - [[40.0, 30.0], [0.0, 30.0]]
    - [[0.0, 30.0], [0.0, 0.0]]
  obstacles:                 # rectangles [x_min, y_min, x_max, y_max] (m)
    - [33.0, 19.0, 40.0, 20.0]       # a pier, 7 m out from the quay, 2.5 m past the berthed bow
    - [38.0, 6.0, 39.7, 11.0]        # a moored vessel along the quay, 2.5 m astern of the berth
  berth: [38.64, 15.0, 1.5707963]    # x, y, psi: hull 1 m off the quay, heading east (parallel)
  start:                     # reset distribution over the approach area
    x: [25.0, 33.0]          # m (the berth is 5.6 to 13.6 m north of it)
    y: [7.0, 23.0]           # m
    heading_noise: 0.7854    # psi = bearing to the berth + U(-h, h), rad
    surge: [0.0, 0.3]        # initial u, m/s (v = r = 0)
    min_clearance: 1.5       # resample starts closer than this to any obstacle (m)
  success:                   # docked: all of these at once (ends the episode)
    distance: 0.5            # m, position error
    heading: 0.17453293      # rad (10 degrees)
    speed: 0.1               # m/s, sqrt(u^2 + v^2)
    yaw_rate: 0.05           # rad/s
  reward:
    progress: 1.0            # per metre of progress in (shaped) distance to the berth
    heading: 1.0             # weight of |psi~| * near in the potential (per rad)
    speed: 2.0               # weight of |(u, v)| * near in the potential
    yaw_rate: 2.0            # weight of |r| * near in the potential
    near_scale: 2.0          # near = exp(-distance / near_scale)
    dock_bonus: 0.1          # per step, times exp(-d / bonus_distance) exp(-|psi~| / bonus_heading)
    bonus_distance: 0.5      # m
    bonus_heading: 0.2       # rad
    time: 0.005              # per-step cost
    effort: 0.002            # per-step cost times mean squared normalised action
    collision: 20.0          # penalty, ends the episode
    success: 50.0            # bonus, ends the episode (> the discounted holding bonus, 10)
network:                     # brax PPO networks (tanh-normal policy)
  policy_hidden_layer_sizes: [64, 64]
  value_hidden_layer_sizes: [128, 128]
  activation: swish
max_train_minutes: 44        # wall-clock cap: stop at the first evaluation after it
ppo:                         # keyword arguments of brax.training.agents.ppo.train
  num_timesteps: 28000000
  num_evals: 20
  num_eval_envs: 128
  deterministic_eval: true
  num_envs: 256
  batch_size: 256
  num_minibatches: 8
  unroll_length: 20
  num_updates_per_batch: 4
  learning_rate: 0.0003
  entropy_cost: 0.005
  discounting: 0.99
  gae_lambda: 0.95
  clipping_epsilon: 0.2
  reward_scaling: 1.0
  max_grad_norm: 0.5
  normalize_observations: true
evaluation:
  episodes: 500              # from the start distribution; same starts for the random policy
  seed: 12345
surrogate:                   # scripts/fit_docking_surrogate.py (lmtcfe_jax/policies/docking/surrogate.npz, surrogate_pose.npz)
  views: [obs, pose]         # one tree per feature view (lmtcfe_jax.views), same settings
  max_leaves: 312
  seed: 0
  rounds: 2                  # refinement rounds (states where the tree is worst)
  samples_per_round: 40000   # on-policy observations (episodes up to docking or collision)
  holdout: 20000
  estimator:                 # LinearModelTreeRegressor keyword arguments (but feature_groups)
    min_samples_leaf: 50
  feature_groups:            # the estimator's, per view
    obs: [[0, 1, 2], [3, 4], [5, 6, 7]]   # berth pose, obstacle, velocities
    pose: [[0, 1, 2], [3, 4, 5]]          # berth pose, velocities
explain:                     # `lmtcfe explain docking [--config configs/docking.yaml]`: the embedded defaults
  view: pose                 # pose: (x~, y~, psi~, u, v, r), d_obs and psi_obs computed from the pose | obs: the 8 observations
  states: 10000              # on-policy states explained in one call
  mode: change               # change: the smallest change of state after which a command moves by min_change
                             # | contrast: the paper's "what if" objective | target: "why not Y"
  min_change: [2.0, 5.0, 0.3, 5.0, 0.3]   # change mode: least change of F_bow N, F_port N, alpha_port rad, F_stbd N, alpha_stbd rad
  change_direction: either   # change mode: either | up | down (or one per command)
  support: data              # data: counterfactuals only where the surrogate saw fitting data | leaf: anywhere in a leaf
  support_margin: 0.0        # feature scales the data support is widened by
  min_support: 1             # leaves of fewer fitting samples are no candidates
  target: null               # 5 commands (N, N, rad, N, rad); null: each state's own command
  target_action: 0           # ... with this action shifted (0 F_bow, 1 F_port, 2 alpha_port, 3 F_stbd, 4 alpha_stbd)
  target_shift: 5.0          # ... by this much in its unit (minus it where plus leaves the thruster's range)
  target_tolerance: 0.1      # target met: within this many output scales in every output
  immutable_obstacle: false  # obs view: true keeps d_obs and psi_obs unchanged
  feasibility: none          # obs view: pose keeps d_obs, psi_obs equal to what the pose (x~, y~, psi~) gives, at every solver step (slower)
  output_bounds: null        # 'actuators': the surrogate's outputs at x_cf within the thrusters' limits (contrast and target mode; much slower)
  num_explanations: 1
  candidates: all            # 'all' or a number of leaves
  alpha: 1.0
  beta: 1.0
  sparsity: 0.0
  correction_rounds: 2       # Gauss-Newton rounds on the black box in each counterfactual's leaf (3 and 4 change nothing measurable)
  target_rounds: auto        # trust-region rounds for counterfactuals the policy does not confirm (auto: 8 in change and target mode)
  seed: 0
  policy: null               # policy file; null: the shipped one
  surrogate: null            # tree file (FlatTree.save); null: the shipped one of the view
  examples: 3                # explanations printed as tables
  figure_states: 4           # harbour panels in figure.png (0: no figure)
  out: lmtcfe_out/docking_{view}_{mode}

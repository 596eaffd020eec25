# `lmtcfe explain synthetic --config configs/synthetic.yaml`: these are the embedded defaults.
features: 4          # inputs of the built-in smooth black box
outputs: 2           # its outputs
leaves: 128          # leaves of the fitted linear model tree
fit_rounds: 2        # refinement rounds of fit_surrogate
fit_samples: 20000   # states per fitting round
states: 4096         # states explained in one call
mode: contrast       # contrast | target | change
min_change: null     # change mode: the least change of the outputs (a number, or one per output)
change_direction: either   # change mode: either | up | down (or one per output)
support: leaf        # leaf | data (counterfactuals only where the tree saw fitting data)
support_margin: 0.0  # feature scales the data support is widened by
min_support: 1       # leaves of fewer fitting samples are no candidates
target: null         # target outputs Y (target mode); null: the first state's output + a quarter scale
num_explanations: 1
candidates: all      # all | number of leaves from the ordering
alpha: 1.0
beta: 1.0
sparsity: 0.0
correction_rounds: 0      # Gauss-Newton rounds on the black box in each counterfactual's leaf (4 helps)
target_rounds: 0          # target and change mode: trust-region rounds for counterfactuals still missing the target (16 helps)
seed: 0
examples: 3          # explanations printed in words
out: null            # directory for results.npz and summary.json

# `lmtcfe explain synthetic --config configs/synthetic.yaml`: these are the embedded defaults.
features: 4          # inputs of the built-in smooth black box
outputs: 2           # its outputs
leaves: 128          # leaves of the fitted linear model tree
fit_rounds: 2        # refinement rounds of fit_surrogate
fit_samples: 20000   # states per fitting round
states: 4096         # states explained in one call
mode: contrast       # contrast | target
target: null         # target outputs Y (target mode); null: the first state's output + a quarter scale
num_explanations: 1
candidates: all      # all | number of leaves from the ordering
alpha: 1.0
beta: 1.0
sparsity: 0.0
correction_rounds: 0      # Gauss-Newton rounds on the black box in each counterfactual's leaf (4 helps)
target_rounds: 0          # target mode: trust-region rounds for counterfactuals still missing the target (16 helps)
seed: 0
examples: 3          # explanations printed in words
out: null            # directory for results.npz and summary.json

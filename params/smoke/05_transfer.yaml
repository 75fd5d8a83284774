# smoke profile (CI): the smallest run that executes every cell of the notebook
victims: [r2dreamer, dreamer]
tasks: [dmc/cartpole-balance]
pairs: all
seeds: [20, 21]
episode_frames: 16
checkpoints: zoo
store: null
figures: null
executor: local
workers: 0
confidence: 0.95
n_resamples: 200
seed: 0
objectives: [policy_divergence]
optimizers: [mifgsm]
eps: [0.0, 0.04]
convergence: 1

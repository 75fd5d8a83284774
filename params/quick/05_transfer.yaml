# quick profile: the shipped tiny zoo on 2 CPU cores (arb4wm reproduce, the README's main job)
victims: [r2dreamer, dreamer, dreamerpro, infonce]
tasks: [dmc/cartpole-balance]
pairs: available
seeds: [20, 21, 22, 23, 24]
episode_frames: 100
checkpoints: zoo
store: null
figures: null
executor: local
workers: 2
confidence: 0.95
n_resamples: 2000
seed: 0
objectives: [policy_divergence]
optimizers: [mifgsm]
eps: [0.0, 0.08]
convergence: 2

# quick profile: the shipped tiny zoo on 2 CPU cores (arb4wm reproduce, the README's main job)
victims: [r2dreamer, dreamer, dreamerpro, infonce]
tasks: [dmc/cartpole-balance, dmc/reacher-easy]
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
objectives: [latent_drift, random]
optimizers: [fgsm]
eps: [0.0, 0.08]
modes: [full, first_half, second_half, 'sparse:2', 'sparse:4', 'sparse:6', 'timed:2', 'timed:6']
drift_objective: latent_drift
drift_optimizer: fgsm
drift_eps: 0.08
convergence: 2

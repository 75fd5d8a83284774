# quick profile: the shipped tiny zoo on 2 CPU cores (arb4wm reproduce, the README's main job)
victims: [r2dreamer, dreamer, dreamerpro, infonce]
tasks: [dmc/cartpole-balance, dmc/reacher-easy]
pairs: available
seeds: [20, 21, 22, 23, 24, 25, 26, 27, 28, 29]
episode_frames: null
checkpoints: zoo
store: null
figures: null
executor: local
workers: 2
confidence: 0.95
n_resamples: 2000
seed: 0

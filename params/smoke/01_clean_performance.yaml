# smoke profile (CI): the smallest run that executes every cell of the notebook
# only what differs from the notebook's parameters cell (the quick profile)
victims: [r2dreamer, dreamer]
tasks: [dmc/cartpole-balance]
pairs: all
seeds: [150, 151]  # the smoke block (arb4wm.seeds)
episode_frames: 16
workers: 0
n_resamples: 200

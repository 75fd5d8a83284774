# smoke profile (CI): the smallest run that executes every cell of the notebook
# only what differs from the notebook's parameters cell (the quick profile)
config: {victim: r2dreamer, task: dmc/cartpole-balance, objective: policy_divergence, mode: first_half, optimizer: fgsm, eps: 0.04, steps: 1, seeds: 150-151, episode_frames: 16}

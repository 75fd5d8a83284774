# standard profile: the interface's starting seeds from the standard block; its cells go to the
# default store (results/), never into the committed results/standard/ (full length only)
config: {victim: r2dreamer, task: dmc/cartpole-balance, objective: policy_divergence, mode: first_half, optimizer: pgd, eps: 0.04, steps: 10, seeds: '300-304', episode_frames: 200, eps_grid: '0, 0.02, 0.04'}

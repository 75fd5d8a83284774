# paper profile: the paper's full grid; needs paper-preset checkpoints (GPU) and a Ray cluster
# only what differs from the notebook's parameters cell (the quick profile)
config: {victim: r2dreamer, task: dmc/reacher-easy, objective: policy_divergence, mode: first_half, optimizer: pgd, eps: 0.04, steps: 10, seeds: 20-39, episode_frames: 0, eps_grid: '0, 0.02, 0.04, 0.08,
    0.12, 0.16'}
autorun: false
save_report: false

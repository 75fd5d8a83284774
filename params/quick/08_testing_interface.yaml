# quick profile: the shipped tiny zoo on 2 CPU cores (arb4wm reproduce, the README's main job)
config: {victim: r2dreamer, task: dmc/cartpole-balance, objective: policy_divergence, mode: first_half, optimizer: pgd, eps: 0.04, steps: 10, seeds: 20-24, episode_frames: 200, eps_grid: '0, 0.02, 0.04'}
autorun: true
save_report: true
figures: null

# smoke profile (CI): the smallest run that executes every cell of the notebook
config: {victim: r2dreamer, task: dmc/cartpole-balance, objective: policy_divergence, mode: first_half, optimizer: fgsm, eps: 0.04, steps: 1, seeds: 20-21, episode_frames: 16}
autorun: true
save_report: true
figures: null

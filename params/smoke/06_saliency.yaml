# smoke profile (CI): the smallest run that executes every cell of the notebook
# only what differs from the notebook's parameters cell (the quick profile)
victims: [r2dreamer, dreamer]
task: dmc/cartpole-balance
pairs: all
frame: 4
objectives: [policy_divergence]
steps: 2
stride: 8
seed: 150  # the smoke block (arb4wm.seeds)

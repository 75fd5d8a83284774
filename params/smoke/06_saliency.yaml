# smoke profile (CI): the smallest run that executes every cell of the notebook
victims: [r2dreamer, dreamer]
task: dmc/cartpole-balance
pairs: all
checkpoints: zoo
figures: null
seed: 20
frame: 4
objectives: [policy_divergence]
eps: 0.06
steps: 2
patch: 8
stride: 8
fill: 0.5
attack_seed: 0

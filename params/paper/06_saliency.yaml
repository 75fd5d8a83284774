# paper profile: the paper's full grid; needs paper-preset checkpoints (GPU) and a Ray cluster
victims: [dreamer, r2dreamer, infonce, dreamerpro]
task: dmc/reacher-easy
pairs: all
checkpoints: runs/paper/{agent}-{task_slug}/checkpoint.pt
figures: null
seed: 20
frame: 20
objectives: [policy_divergence, policy_entropy, value_suppression, latent_drift, dynamics_consistency]
eps: 0.06
steps: 10
patch: 8
stride: 4
fill: 0.5
attack_seed: 0

# quick profile: the shipped tiny zoo on 2 CPU cores (arb4wm reproduce, the README's main job)
victims: [r2dreamer, dreamer, dreamerpro, infonce]
task: dmc/reacher-easy
pairs: available
checkpoints: zoo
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

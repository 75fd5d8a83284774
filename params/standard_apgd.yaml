# The standard profile's attack-strength cells (wave 1, step 2, after 02's): APGD on the same
# pairs, objectives, budgets and seeds as 02's PGD cells, for the pre-registered comparison
# (analysis.paired_optimizer_differences: APGD - PGD per cell and seed, pooled per seed; "at
# least as strong" when the one-sided 95% t upper bound of the mean is below 0.02 nAUC).
# Seeds: the standard block's first n = 11, as params/standard/ (fixed by the pilot: SD 0.0241,
# power 0.82 at delta = 0.02; docs/standard.md).
name: standard-apgd
victims: [dreamer, r2dreamer, infonce, dreamerpro]
tasks: [dmc/cartpole-balance, dmc/reacher-easy, dmc/walker-stand, dmc/ball-in-cup-catch, metaworld/button-press, metaworld/reach]
pairs: gated
checkpoints: zoo
objectives: [policy_divergence, policy_entropy, value_suppression, latent_drift, dynamics_consistency]
optimizers: [apgd]
eps: [0.0, 0.04, 0.08]
seeds: [300, 301, 302, 303, 304, 305, 306, 307, 308, 309, 310]
episode_frames: null
seed: 0
device: cpu

# The standard profile's pilot: it measures the per-seed SD of the attack-strength comparison's
# pooled difference (analysis.strength_pilot: APGD against PGD, nAUC over eps 0-0.08, paired by
# seed, pooled over the cells) and fixes the standard profile's n from it: the smallest n >= 10
# at which the one-sided t-test at delta = 0.02 nAUC has 80% power. Its seeds are the pilot
# block (arb4wm.seeds: 120-149), never reported. One victim per task: the first, in the order
# dreamer, r2dreamer, infonce, dreamerpro, that passes the gate and meets the floor, else the
# first that passes the gate (arb4wm zoo); reacher-easy has none (no victim passes its gate).
# One objective, value suppression (docs/standard.md says why).
name: standard-pilot
victims: [dreamer, r2dreamer, infonce, dreamerpro]
tasks: [dmc/cartpole-balance, dmc/walker-stand, dmc/ball-in-cup-catch, metaworld/button-press, metaworld/reach]
pairs: [dreamer@dmc/cartpole-balance, infonce@dmc/walker-stand, dreamer@dmc/ball-in-cup-catch, dreamer@metaworld/button-press, r2dreamer@metaworld/reach]
checkpoints: zoo
objectives: [value_suppression]
optimizers: [pgd, apgd]
eps: [0.0, 0.04, 0.08]
modes: [full]
defenses: [null]
adaptive: [false]
sources: [null]
seeds: [120, 121, 122, 123, 124, 125, 126, 127, 128, 129]
episode_frames: null
seed: 0
device: cpu

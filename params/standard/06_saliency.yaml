# standard profile: one frame of the standard block's first seed, the gated victims on
# reacher-easy; saliency over >= 10 seeds x 5 frames with intervals is not in wave 1
pairs: gated
seed: 300

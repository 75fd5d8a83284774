# quick profile: the shipped tiny zoo on 2 CPU cores (arb4wm reproduce, the README's main job)
store: null
figures: null
weights: [0.55, 0.15, 0.15, 0.15]
confidence: 0.95
n_resamples: 1000
seed: 0

# paper profile: the paper's full grid; needs paper-preset checkpoints (GPU) and a Ray cluster
store: null
figures: null
weights: [0.55, 0.15, 0.15, 0.15]
confidence: 0.95
n_resamples: 1000
seed: 0

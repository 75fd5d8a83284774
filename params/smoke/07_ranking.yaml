# smoke profile (CI): the smallest run that executes every cell of the notebook
store: null
figures: null
weights: [0.55, 0.15, 0.15, 0.15]
confidence: 0.95
n_resamples: 200
seed: 0

# smoke profile (CI): the smallest run that executes every cell of the notebook
# only what differs from the notebook's parameters cell (the quick profile)
{n_resamples: 200}

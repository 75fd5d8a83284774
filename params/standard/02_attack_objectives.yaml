# standard profile ("ARB4WM-standard v1"): the paper's protocol on the zoo at full length, computed
# once in the background and kept in results/standard/ (arb4wm reproduce --profile standard
# rebuilds its tables from that store). Victims: pairs gated (the competence gate on the gate
# block and the convergence floor, arb4wm zoo). Seeds: the standard block (arb4wm.seeds,
# 300-499), its first n = 11, fixed by the pilot (params/standard_pilot.yaml; docs/standard.md):
# per-seed SD of the pooled APGD - PGD difference 0.0241, power 0.82 at delta = 0.02.
# only what differs from the notebook's parameters cell (the quick profile)
pairs: gated
seeds: [300, 301, 302, 303, 304, 305, 306, 307, 308, 309, 310]
episode_frames: null
store: results/standard
workers: 1
optimizers: [fgsm, pgd]
eps: [0.0, 0.04, 0.08]
convergence: 4

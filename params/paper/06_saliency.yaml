# paper profile: the paper's full grid; needs paper-preset checkpoints (GPU) and a Ray cluster
# only what differs from the notebook's parameters cell (the quick profile)
victims: [dreamer, r2dreamer, infonce, dreamerpro]
pairs: all
checkpoints: runs/paper/zoo  # the zoo directory `arb4wm zoo train --preset paper` writes

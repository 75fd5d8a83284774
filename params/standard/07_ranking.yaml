# standard profile: ranks the standard store's results (the four paper dimensions; 03 runs
# sparse:2)
store: results/standard

# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 07 — Robustness overview and ranking (Fig. 10)
#
# Four dimensions per victim, **read from the results the other notebooks wrote to the results
# store** (no episode is re-run: nAUC and recovery are recomputed from the stored episodes; run
# 02–04 of the same profile first): full-frame nAUC
# (notebook 02), first-half and sparse n = 2 nAUC (03), and mean defense recovery over naive and
# adaptive attacks (04; as in the paper, only on the tasks the temporal analysis also covers).
# Each dimension is min–max normalised across victims and mapped onto the
# observed full-frame nAUC range; the weighted sum (weights 0.55 / 0.15 / 0.15 / 0.15 by default)
# ranks the victims.
#
# *What to look at:* whether one victim dominates on every axis or the ranking hinges on the
# weights — the radar shows the trade-offs the single score hides.

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; the profile whose 02-04 results are ranked
store = None  # results folder; None: $ARB4WM_RESULTS, else results/ in the repository
figures = None  # output folder; None: figures/<profile>/
weights = [0.55, 0.15, 0.15, 0.15]  # full-frame, first-half, sparse every 2nd frame, defense recovery
confidence = 0.95
n_resamples = 1000
seed = 0

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "07_ranking")
OUT = nb.output_dir(P, "07_ranking")  # staged here until the last cell publishes them all
P

# %%
import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

frames, exps = nb.load_results(P, ["02_attack_objectives", "03_temporal_modes", "04_defenses",
                                   "05_transfer"])
full = analysis.nauc_cells(frames["02_attack_objectives"], confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
modes = analysis.nauc_cells(frames["03_temporal_modes"], extra=("mode", "n"), confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
rec = analysis.recovery_cells(frames["04_defenses"])
# beside the point order: P(rank = k) over seed resamples, the same seeds for every victim and dimension
episodes = tuple(frames[k] for k in ("02_attack_objectives", "03_temporal_modes", "04_defenses"))
table = analysis.ranking_table(full, modes, rec, weights=P.weights, episodes=episodes,
                               n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(table, OUT, "ranking")
display(Markdown(f"**{table.attrs['title']}**. {table.attrs['rank_frequencies']}.\n\n"
                 + nb.markdown_table(table, ".3f")))
# a ragged zoo: which victim has which task, and the ranking on the tasks they all have
written += nb.like_for_like(frames["02_attack_objectives"], [full, modes, rec],
                            lambda *f: analysis.ranking_table(*f, weights=P.weights), OUT, "ranking_common_tasks")

# %%
fig = plots.radar(table, analysis.RANKING_DIMENSIONS)
written += nb.save_figure(fig, OUT, "ranking_radar")
plt.show()
print("ranking:", " > ".join(table.victim))

# %% [markdown]
# ## The findings table
#
# Every qualitative finding of the paper, tested on this profile's results of notebooks 02-05
# (`arb4wm.findings`: its statistic, one-sided null, direction and margin fixed in code; the
# rows are one family, Holm-adjusted): **holds**, **contradicted** or **unresolved** (with the
# minimum detectable effect at this n), or **not measured**. The ranking's row ranks these
# checkpoints (one training seed per agent and task), not the algorithms.

# %%
from arb4wm import findings
summary = findings.show(frames)
written += nb.save_table(summary, OUT, "findings")

# %%
nb.provenance(OUT, "07_ranking", P, written, extra=dict(
    cells={name: [c.key for c in e.cells()] for name, e in exps.items()}))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))

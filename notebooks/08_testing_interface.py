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
# # 08 — Robustness testing interface (Fig. 9)
#
# Configure an attack on the left and press **Run**: the clean and the attacked rollout of the
# first seed replay side by side (one play/scrub control drives both, the amplified perturbation is
# the third view), the per-step reward and internal diagnostics sit under them with the attacked
# steps shaded, and the safety report on the right gives the clean and attacked scores with 95%
# intervals over the seeds, the robustness score (nAUC) when an ε grid is set, recovery and
# adaptive gap when a defense is chosen, and findings computed from the data. **Save report**
# writes a self-contained HTML file (figures and replay embedded, the replay also as a GIF) under
# `figures/<profile>/reports/`. Every run is a cell of the grid, computed into the results
# store (or read from it, when a notebook or `arb4wm evaluate` already has it).
#
# Serve it as a standalone page with `arb4wm ui`. Run headless (papermill) with `autorun` and
# `save_report` set, as the smoke profile does.

# %% tags=["parameters"]
profile = "quick"  # smoke, quick or paper; reports go to figures/<profile>/reports/
config = {"victim": "r2dreamer", "task": "dmc/cartpole-balance", "objective": "policy_divergence", "mode": "first_half", "optimizer": "pgd", "eps": 0.04, "steps": 10, "seeds": "200-204", "episode_frames": 200, "eps_grid": "0, 0.02, 0.04"}  # UIConfig fields to preload, e.g. {"victim": "r2dreamer", "eps": 0.04}
autorun = True  # press Run once the app is shown
save_report = True  # then press Save report
figures = None  # output folder; None: figures/<profile>/
store = None  # results folder; None: $ARB4WM_RESULTS or results/

# %%
from arb4wm import notebook as nb
P = nb.parameters(globals(), "08_testing_interface")
OUT = nb.output_dir(P)

# %%
from IPython.display import display
from arb4wm import ui

app = ui.TestingApp(config=ui.UIConfig(**P.config), presets=ui.presets(), report_dir=OUT / "reports",
                  store=nb.results_store(P))
display(app.widget)

# %%
written = []
if P.autorun:
    report = app.run()
    assert report is not None, app.status.value
    print("clean", round(report.clean["score"], 3), "attacked", round(report.attacked["score"], 3))
    if P.save_report:
        path = app.save()
        written += [str(path.relative_to(OUT)), str(path.with_suffix(".gif").relative_to(OUT))]
        print("report:", nb.shown(path))
if P.autorun:  # a headless run records its provenance; interactive use (arb4wm ui) writes nothing
    _ = nb.provenance(OUT, "08_testing_interface", P, written)

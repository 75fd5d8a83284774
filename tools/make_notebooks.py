"""Write the source notebooks under notebooks/ (no outputs): the notebooks are generated, edit this file.

    python tools/make_notebooks.py [OUT_DIR]      # default: notebooks/ of this repository

tests/test_generated.py checks that the committed notebooks are exactly what this writes.
"""
import sys
from pathlib import Path

import nbformat as nbf

OUT = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "notebooks"
OUT.mkdir(parents=True, exist_ok=True)


def nb(cells):
    n = nbf.v4.new_notebook()
    n.metadata = {"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
                  "language_info": {"name": "python"}}
    out = []
    for i, (kind, src, *tags) in enumerate(cells):
        c = nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src)
        c.id = f"cell-{i:02d}"  # stable ids: regenerating a notebook gives a minimal diff
        if tags:
            c.metadata["tags"] = list(tags)
        out.append(c)
    n.cells = out
    return n


def setup(name: str, show: bool = True):
    """The cell that validates a notebook's parameters (by ``name``'s schema) and picks its
    output folder; ``show`` ends it by displaying the parameters."""
    if name == "08_testing_interface":  # reports are saved one by one, each file atomically
        out = "OUT = nb.output_dir(P)"
    else:
        out = (f'OUT = nb.output_dir(P, "{name}")  # staged here until the last cell publishes '
               f'them all')
    src = f"""from arb4wm import notebook as nb
P = nb.parameters(globals(), "{name}")
{out}"""
    return ("code", src + ("\nP" if show else ""))


COMMON_PARAMS = '''profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = ["dreamer", "r2dreamer", "infonce", "dreamerpro"]
tasks = ["dmc/cartpole-balance"]
pairs = "available"  # available: skip victim-task pairs without a checkpoint; all: none missing
seeds = list(range(20, 30))  # evaluation episode seeds; the paper uses 20-39
episode_frames = None  # None: the task's full length, 1000 frames on DMC
checkpoints = "zoo"  # zoo: the shipped victims; or a path template with {agent} and {task_slug}
store = None  # results folder; None: $ARB4WM_RESULTS, else results/ in the repository
figures = None  # output folder; None: figures/<profile>/
executor = "local"  # local or ray
workers = 0  # local worker processes; 0 runs the cells in this kernel
confidence = 0.95  # bootstrap confidence level
n_resamples = 2000  # bootstrap resamples, BCa, seeded
seed = 0  # seed of every random draw in attacks and bootstrap'''


AUDIT_MD = """## Attack audit: is the attack as strong as it should be?

Computed from this notebook's own results (checks 5, 6, 7, 9, 12 and 13 of the attack sanity
checks; `arb4wm.analysis.attack_audit`): the score should not rise with ε, PGD/APGD
should be at least as damaging as FGSM, twice the iterations should lower nAUC by less than 0.02
(on the `convergence` curves the grid reran so), every gradient objective should be at least as
damaging as random noise of the same ε, the adaptive attack at least as damaging as the naive
one, and the victim's own attack at least as damaging as a transferred one. Each comparison pairs episodes by seed; a
⚠️ marks a check with a comparison that fails beyond chance."""


def audit(suffix=""):
    return [("md", AUDIT_MD), ("code", f"""written += nb.audit(df, OUT, P, "attack_audit{suffix}", exp=exp)""")]


nb01 = nb([
    ("md", """# 01 — Clean performance (Table 1) and the zoo's training curves

What a victim scores with no attack: the reference every robustness number is normalised by.
**Table 1** gives the clean normalised score (Eq. 12: mean over a benchmark's tasks) per victim,
with a 95% bootstrap interval over evaluation seeds. Below it, per task, the same scores next to
two baseline policies (uniformly random and do-nothing), and the training curves stored in the
checkpoints.

*What to look at:* a victim is only worth attacking if it clearly beats both baselines — an
attack on an agent that never learned the task measures nothing. The `quick` profile uses the
CPU-trained `tiny` zoo on the DMC tasks it ships; the paper's Table 1 covers 10 DMC + 10
MetaWorld tasks with 12M-parameter victims (the `paper` profile)."""),
    ("code", COMMON_PARAMS, "parameters"),
    setup("01_clean_performance"),
    ("code", """import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

exp = nb.notebook_experiment("01_clean_performance", P)
df = nb.compute(exp, P)  # computes only the cells the results store does not hold yet
print(f"{len(df)} clean episodes: {len(exp.victim_tasks())} victim-task pairs x {len(P.seeds)} seeds")"""),
    ("md", "## Table 1 — clean normalised score per victim and benchmark"),
    ("code", """table1 = analysis.table1(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(table1, OUT, "table1_clean")
display(Markdown(nb._markdown(table1, ".3f")))
if coverage := analysis.task_coverage(df):  # a ragged zoo: say which victim has which task
    display(Markdown(coverage))"""),
    ("md", """## Per task, against the baselines

Bars: mean clean score with its 95% CI over the evaluation seeds. Black ticks: the uniform-random
(dotted) and do-nothing (dashed) policies on seeds 20–39 at full length, as measured when the
zoo was built (`arb4wm zoo`)."""),
    ("code", """clean = analysis.clean_scores(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
base = analysis.zoo_baselines(P.tasks) if P.checkpoints == "zoo" else {}
for t, b in base.items():
    clean.loc[clean.task == t, "random policy"] = b["random"]
    clean.loc[clean.task == t, "do-nothing policy"] = b["zero"]
written += nb.save_table(clean, OUT, "clean_per_task")
fig = plots.clean_bars(clean, base)
written += nb.save_figure(fig, OUT, "clean_per_task")
plt.show()
display(Markdown(nb._markdown(clean, ".3f")))"""),
    ("md", """## Training curves

The score on the trainer's periodic evaluation seeds (4 episodes: seeds 50–53, 20–23 for the first
zoo) logged during training, against environment steps (2 frames each), read from each checkpoint;
grey: DreamerV3's published mean ± std at the same frames (`arb4wm/data/`)."""),
    ("code", """curves = analysis.training_curves(exp)
written += nb.save_table(curves, OUT, "training_curves")
reference = analysis.dreamerv3_reference(P.tasks)  # DreamerV3's published curves (DMC only)
fig = plots.training_curves(curves, base, reference)
written += nb.save_figure(fig, OUT, "training_curves")
plt.show()"""),
    ("md", """## How each victim was chosen

The tables report seeds 20–39. A victim whose weights were chosen on some of those seeds scores
itself partly on its own selection, so for each zoo victim: the seeds that chose it, the score it
is reported with, the score over the reported seeds that took no part in choosing it, and
DreamerV3's published score at the same training frames (DMC). Since the trainer's periodic
evaluation moved to seeds 50+ (validation 40–49), new victims are never chosen on 20–39; the first
zoo's victims were chosen on 20–23 and are flagged here."""),
    ("code", """if P.checkpoints == "zoo":
    selection = analysis.zoo_selection(P.victims, P.tasks)
    written += nb.save_table(selection, OUT, "zoo_selection")
    display(Markdown(nb._markdown(selection, ".3f")))
    flagged = selection[selection["chosen on reported seeds"] != "no"]
    if len(flagged):
        display(Markdown(f"**Warning:** {len(flagged)} of {len(selection)} victims were chosen on "
                         "seeds they are reported on; compare their `unselected seeds` score with "
                         "the reported one before reading Table 1."))"""),
    ("code", """nb.provenance(OUT, "01_clean_performance", P, written,
              extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))"""),
])

nb02 = nb([
    ("md", """# 02 — Attack objectives: score vs ε (Figs. 2–3), mean nAUC (Table 2), strongest objective (Table 3)

Each victim is attacked on every frame (full-frame mode) by the five white-box objectives — policy
divergence, policy entropy, value suppression, latent drift, dynamics consistency — and by uniform
random noise of the same L∞ budget, with a single-step (FGSM) and an iterative (PGD) optimiser.

*What to look at:* how fast each curve falls from the clean score at ε = 0; whether the gradient
objectives beat random noise of the same size (if not, the victim is not gradient-fragile at that
budget); and whether the iterative optimiser (solid) is stronger than the single-step one (dashed).
**Table 2** condenses each curve into its clean-normalised area (nAUC, Eq. 14; 1 = no damage,
lower = more damage), averaged over tasks and optimisers (Eq. 15), and **Table 3** counts how often
each objective is the strongest per victim–task pair. The `quick` profile runs short episodes on
few seeds with a coarse ε grid; the paper uses 20 seeds, full episodes and 20 tasks."""),
    ("code", COMMON_PARAMS + '''
objectives = ["policy_divergence", "policy_entropy", "value_suppression", "latent_drift", "dynamics_consistency", "random"]
optimizers = ["fgsm", "pgd"]  # fgsm is single-step, pgd and mifgsm iterative
eps = [0.0, 0.02, 0.04, 0.08]  # L-inf budgets on the 0-1 pixel scale, starting at 0
convergence = 2  # iterative attack curves rerun with twice the iterations (audit check 7)''', "parameters"),
    setup("02_attack_objectives"),
    ("code", """import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

exp = nb.notebook_experiment("02_attack_objectives", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")"""),
    ("md", "## Score vs ε, one panel per victim (Figs. 2–3)"),
    ("code", """curves = analysis.attack_curves(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(curves, OUT, "attack_curves")
for task in curves.task.unique():
    fig = plots.attack_curves(curves, task)
    written += nb.save_figure(fig, OUT, "attack_curves_" + task.replace("/", "-"))
    plt.show()"""),
    ("md", "## Table 2 — mean nAUC per victim and objective"),
    ("code", """cells = analysis.nauc_cells(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written += nb.save_table(cells, OUT, "nauc_cells")
table2 = analysis.table2(cells)
written += nb.save_table(table2, OUT, "table2_mean_nauc")
display(Markdown(nb._markdown(table2, ".3f")))
# a ragged zoo: which victim has which task, and Table 2 on the tasks they all have
written += nb.like_for_like(df, [cells], analysis.table2, OUT, "table2_common_tasks")
fig = plots.table_heatmap(table2, "mean nAUC (1 = no damage)")
written += nb.save_figure(fig, OUT, "table2_mean_nauc")
plt.show()
order = analysis.objective_ranking(table2)
print("objectives from strongest (lowest mean nAUC over victims) to weakest:", " > ".join(order))"""),
    ("md", """## Table 3 — how often each objective is the strongest

`count` is the paper's statistic. Pair by pair (`table3_pairs`), `margin` is how much lower the
winner's nAUC is than the runner-up's, and `win_share` is how often the winner stays the winner
when the episode seeds are resampled (paired bootstrap: every objective attacks the same seeds).
`count_sure` counts only the wins with `win_share` ≥ `confidence`. A share near 1/2 is a coin toss,
and that count can flip on another CPU or seed set."""),
    ("code", """pairs = analysis.strongest_per_pair(df, n_resamples=P.n_resamples, seed=P.seed)
written += nb.save_table(pairs, OUT, "table3_pairs")
table3 = analysis.table3(cells, pairs, sure=P.confidence)
written += nb.save_table(table3, OUT, "table3_strongest")
display(Markdown(nb._markdown(table3, ".2f")))
display(Markdown(nb._markdown(pairs, ".3f")))
print(f"{int((pairs.win_share >= P.confidence).sum())} of {len(pairs)} pairs have a winner that "
      f"holds in >= {P.confidence:.0%} of {P.n_resamples} resamples")"""),
    ("md", """## The attack settings: paper and strong

With `optimizers: [paper, strong]` the grid runs both named settings: `paper` is the paper's
protocol (FGSM; PGD, 10 steps of ε/10), `strong` what a worst case needs (FGSM; PGD of 2.5ε/10,
whose steps can cross the ball; APGD with restarts). Table 3 is then shown under each, and each
cell's strongest-optimizer nAUC is compared: a stronger attack has the lower nAUC."""),
    ("code", """settings = analysis.complete_settings(df)
if len(settings) > 1:
    for name in settings:
        pairs_s = analysis.strongest_per_pair(analysis.in_setting(df, name), n_resamples=P.n_resamples, seed=P.seed)
        table3_s = analysis.table3(analysis.in_setting(cells, name), pairs_s, sure=P.confidence)
        written += nb.save_table(table3_s, OUT, f"table3_strongest_{name}")
        display(Markdown(f"**Table 3, {name} setting**"))
        display(Markdown(nb._markdown(table3_s, ".2f")))
    gaps = analysis.setting_comparison(cells)
    written += nb.save_table(gaps, OUT, "attack_settings")
    print(f"strong <= paper (strongest optimizer's nAUC) in {gaps.strong_le_paper.mean():.0%} of "
          f"{len(gaps)} victim-task-objective cells; mean gap {gaps.gap.mean():+.3f}")
else:
    print("one attack setting in this grid (" + (", ".join(settings) or "neither complete")
          + "): add optimizers: [paper, strong] to compare them")"""),
    ("md", AUDIT_MD),
    ("code", """written += nb.audit(df, OUT, P, "attack_audit", exp=exp)"""),
    ("code", """nb.provenance(OUT, "02_attack_objectives", P, written,
              extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))"""),
])

nbf.write(nb01, OUT / "01_clean_performance.ipynb")
nbf.write(nb02, OUT / "02_attack_objectives.ipynb")

ATTACK_PARAMS = '''
objectives = ["policy_divergence", "policy_entropy", "value_suppression", "latent_drift", "dynamics_consistency", "random"]
optimizers = ["fgsm", "pgd"]  # fgsm is single-step, pgd and mifgsm iterative
convergence = 2  # iterative attack curves rerun with twice the iterations (audit check 7)'''


def head(name, schema_name):
    return [setup(schema_name), ("code", """import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots""")]


def tail(name):
    return ("code", f"""nb.provenance(OUT, "{name}", P, written, extra=dict(cells=[c.key for c in exp.cells()]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))""")


nb03 = nb([
    ("md", """# 03 — Temporal attack modes (Table 4) and whether the belief recovers

The same objectives as notebook 02, but the perturbation is applied only on some frames:
**full-frame**, the **first half** or the **second half** of the episode, or **sparsely** every
n-th agent step (n = 2, 4, 6; one agent step = two simulator frames at action repeat 2). **Table 4** gives the mean nAUC (over tasks and optimisers) per mode, on
the ε grid the modes share. Beyond the paper, **timed** n is the strategically-timed attack (Lin
et al., IJCAI 2017): the same number of attacked steps as sparse n, ceil(T/n), but chosen online,
per episode, where the victim is most sensitive (its value's gradient at the clean frame is large
against its own past steps); nothing after the current step is known to it.

*What to look at:* attacking half the frames removes much less than half the damage if the
latent state carries the corruption forward — compare first-half with second-half (same number
of attacked frames, different timing). The table cannot show *when* the harm happens, so the
figure below follows the per-step latent drift (the attacked belief's distance from the clean
shadow's) and the critic's value: after a first-half attack stops, does the drift decay back to
zero (the belief recovers) or does it stay (the agent has left the states it knows)? The `quick`
profile uses short episodes and few seeds, so "half" is a few dozen steps."""),
    ("code", COMMON_PARAMS + ATTACK_PARAMS + '''
eps = [0.0, 0.04, 0.08, 0.12]  # the budgets the paper's temporal modes share
modes = ["full", "first_half", "second_half", "sparse:2", "sparse:4", "sparse:6", "timed:2", "timed:4", "timed:6"]
drift_objective = "latent_drift"  # the attack whose per-step traces are plotted
drift_optimizer = "pgd"
drift_eps = 0.08''', "parameters"),
    *head("03", "03_temporal_modes"),
    ("code", """exp = nb.notebook_experiment("03_temporal_modes", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")"""),
    ("md", "## Table 4 — mean nAUC per temporal mode"),
    ("code", """cells = analysis.nauc_cells(df, extra=("mode", "n"), confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(cells, OUT, "temporal_nauc_cells")
table4 = analysis.table4(cells)
written += nb.save_table(table4, OUT, "table4_temporal")
display(Markdown(nb._markdown(table4, ".3f")))
written += nb.like_for_like(df, [cells], analysis.table4, OUT, "table4_common_tasks")
avg = table4.groupby("mode", sort=False)["Avg."].mean()
print("mean Avg. per mode:", ", ".join(f"{m} {v:.3f}" for m, v in avg.items()))"""),
    ("md", """## Strategically timed vs evenly spaced, at the same number of attacked steps

Per victim and n: the mean nAUC of the sparse and the timed attack over the cells that ran both
(same tasks, objectives, optimizers, ε grid and seeds), the mean paired difference timed − sparse
(negative: choosing *when* to attack does more damage than spacing the same budget evenly), and
in how many cells the difference is beyond its CI either way."""),
    ("code", """if {"sparse", "timed"} <= set(df["mode"]):
    timed_cells, timed_summary = analysis.timed_vs_sparse(df, confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
    written += nb.save_table(timed_cells, OUT, "timed_vs_sparse_cells")
    written += nb.save_table(timed_summary, OUT, "timed_vs_sparse")
    display(Markdown(nb._markdown(timed_summary, ".3f")))
else:
    print("this grid's modes have no timed:N beside a sparse:N: nothing to compare")"""),
    ("md", """## Per-step latent drift and value: first-half vs second-half attacks

Mean over episodes. Shaded: the attacked half. Dashed: the value the clean shadow (the same
victim fed the clean frames along the attacked trajectory) assigns."""),
    ("code", """steps = analysis.per_step(exp, nb.results_store(P), P.drift_objective, P.drift_optimizer, P.drift_eps)
written += nb.save_table(steps, OUT, "temporal_per_step")
for task in steps.task.unique():
    fig = plots.per_step(steps, task)
    written += nb.save_figure(fig, OUT, "temporal_per_step_" + task.replace("/", "-"))
    plt.show()
# "while attacked" = the steps the schedule attacked; "after" = from 5 steps past the last one
for (task, victim), g in steps[steps["mode"] == "first_half"].groupby(["task", "victim"]):
    hit = g[g.attacked > 0.5]
    during, after = hit.latent_drift.mean(), g[g.t >= hit.t.max() + 5].latent_drift.mean()
    verdict = ("episode too short to tell" if after != after  # NaN: no steps 5 past the attack
               else "recovers" if after < 0.5 * during else "does not recover")
    print(f"{task} {victim}: first-half attack, mean drift while attacked {during:.3f}, "
          f"after it stops {after:.3f} ({verdict})")"""),
    *audit("_temporal"),
    tail("03_temporal_modes"),
])

nb04 = nb([
    ("md", """# 04 — Input defenses: recovery, naive vs adaptive (Figs. 4–6)

Each attack is repeated with an input defense in front of the victim — JPEG compression, a median
filter, Gaussian noise — once **naive** (the attacker ignores the defense) and once **adaptive**
(BPDA through JPEG/median, EOT over the noise). **Recovery** (Eq. 16) is the fraction of the lost
score the defense wins back: 1 restores the clean score, 0 does nothing, below 0 hurts. We leave it
undefined where the undefended attack removed less than 0.02 of the score (or raised it): the
paper's Eq. 16 is undefined only at equality, but its ratio explodes on seed noise near it. The **adaptive gap** (Eq. 17) is how much of a
defense's recovery disappears once the attacker knows about it.

*What to look at:* a defense that recovers a lot against naive attacks but little against adaptive
ones gives a false sense of security (a large gap). The per-task views pick the tasks with the
highest and the lowest mean recovery (the paper shows Plate Slide Back and Cartpole Balance). The
`quick` profile uses one task, few seeds, one objective besides random and a short ε grid; the
paper averages over eight representative MetaWorld and DMC tasks (it does not list them; the
`paper` profile uses its four temporal-mode DMC tasks and four MetaWorld tasks, Plate Slide Back
included)."""),
    ("code", COMMON_PARAMS + ATTACK_PARAMS + '''
eps = [0.0, 0.04, 0.08]
defenses = ["jpeg", "median", "noise"]  # JPEG quality 75, median 3x3, Gaussian sigma 0.05
adaptive = [False, True]  # False: naive attacker; True: BPDA or EOT through the defense''', "parameters"),
    *head("04", "04_defenses"),
    ("code", """exp = nb.notebook_experiment("04_defenses", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")"""),
    ("md", """## Pooled recovery per defense, naive and adaptive (Fig. 4)

Each bar is the defended cells' summed gains over their summed drops (Eq. 16 pooled: the share of
the attacks' total damage the defense gives back), so a cell whose undefended drop is barely above
the floor cannot swamp the bar; `defense_recovery_cells` keeps every cell's own Eq. 16 value."""),
    ("code", """rec = analysis.recovery_cells(df)
written = nb.save_table(rec, OUT, "defense_recovery_cells")
summary = analysis.recovery_summary(rec)
written += nb.save_table(summary, OUT, "defense_recovery")
fig = plots.recovery_bars(summary)
written += nb.save_figure(fig, OUT, "defense_recovery")
plt.show()
display(Markdown(nb._markdown(summary, ".3f")))
written += nb.like_for_like(df, [rec], analysis.recovery_summary, OUT, "defense_recovery_common_tasks")
print(f"{rec.recovery.isna().sum()} of {len(rec)} cells have undefined recovery "
      "(the undefended attack removed less than 0.02 of the score, or raised it)")"""),
    ("md", "## Adaptive gap (Eq. 17)"),
    ("code", """gaps = analysis.adaptive_gaps(rec)
written += nb.save_table(gaps, OUT, "adaptive_gap")
display(Markdown(nb._markdown(gaps, ".3f")))"""),
    ("md", "## Per-task views: highest and lowest pooled recovery (Figs. 5–6)"),
    ("code", """per_task = analysis.recovery_per_task(rec)  # pooled, as the bars
extremes = list(dict.fromkeys([per_task.index[-1], per_task.index[0]]))
for task in extremes:
    s = analysis.recovery_summary(rec[rec.task == task])
    fig = plots.recovery_bars(s)
    fig.suptitle(f"{task}: pooled recovery {per_task[task]:.3f}", fontsize=10, y=1.02)
    written += nb.save_figure(fig, OUT, "defense_recovery_" + task.replace("/", "-"))
    plt.show()"""),
    *audit("_defenses"),
    tail("04_defenses"),
])

nb05 = nb([
    ("md", """# 05 — Transfer between victims (Fig. 7)

A **source** victim crafts the perturbation (MI-FGSM, on its own belief of the clean frames) and a
different **target** victim acts on the perturbed frames: a black-box threat in which the attacker
owns a similar model. **Transfer drop** = 1 − nAUC of the target under the transferred attack (paper §6.4; larger = more
damage). nAUC contains the clean level, so a harmless attack still shows 1 − clean score: compare
a cell with its column's bracketed white-box drop and with the target's clean score, not with 0.

*What to look at:* off-diagonal cells against the bracketed white-box drop of the same target on
the diagonal — how much of the white-box damage survives the change of model; then which
objectives transfer best and which targets are most exposed. The paper runs reacher-easy with 20
seeds, five objectives and ε up to 0.16; the `quick` profile runs cartpole-balance (the
shipped zoo's only task with more than one victim: a transfer needs two), one objective, six
seeds, 100-frame episodes and ε ∈ {0, 0.08}."""),
    ("code", COMMON_PARAMS.replace('tasks = ["dmc/cartpole-balance"]', 'tasks = ["dmc/cartpole-balance"]  # the paper: dmc/reacher-easy') + '''
objectives = ["policy_divergence", "policy_entropy", "value_suppression", "latent_drift", "dynamics_consistency"]
optimizers = ["mifgsm"]  # momentum iterative FGSM, the paper's transfer optimizer
eps = [0.0, 0.02, 0.04, 0.08, 0.12, 0.16]
convergence = 2  # iterative attack curves rerun with twice the iterations (audit check 7)''', "parameters"),
    *head("05", "05_transfer"),
    ("code", """exp = nb.notebook_experiment("05_transfer", P)
df = nb.compute(exp, P)
print(f"{len(exp.cells())} cells, {len(df)} episodes")"""),
    ("md", "## Source → target transfer drop"),
    ("code", """cells = analysis.nauc_cells(df, extra=("source",), confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
written = nb.save_table(cells, OUT, "transfer_nauc_cells")
matrix, white = analysis.transfer_matrix(cells)
written += nb.save_table(matrix.reset_index(), OUT, "transfer_matrix")
written += nb.save_table(white, OUT, "transfer_white_box")
fig = plots.transfer_heatmap(matrix, white)
written += nb.save_figure(fig, OUT, "transfer_matrix")
plt.show()"""),
    ("md", """## The same, clean-relative: 1 − nAUC / R(0)

The paper's drop above includes each target's clean deficit (a target with clean score 0.3 shows
at least 0.7 under an attack that does nothing). Dividing the area by the target's own clean
score leaves only what the attack removed: 0 = no effect."""),
    ("code", """matrix_rel, white_rel = analysis.transfer_matrix(cells, relative=True)
written += nb.save_table(matrix_rel.reset_index(), OUT, "transfer_matrix_clean_relative")
written += nb.save_table(white_rel, OUT, "transfer_white_box_clean_relative")
fig = plots.transfer_heatmap(matrix_rel, white_rel)
fig.suptitle("clean-relative transfer drop (1 - nAUC / R(0))", fontsize=10, y=1.02)
written += nb.save_figure(fig, OUT, "transfer_matrix_clean_relative")
plt.show()"""),
    ("md", "## Which objectives transfer, and to whom"),
    ("code", """by_obj = analysis.transfer_by(cells, "objective")
by_target = analysis.transfer_by(cells, "victim")
by_obj["transfer drop (clean-rel.)"] = analysis.transfer_by(cells, "objective", relative=True)["transfer drop"]
written += nb.save_table(by_obj, OUT, "transfer_by_objective")
written += nb.save_table(by_target, OUT, "transfer_by_target")
display(Markdown(nb._markdown(by_obj, ".3f")))
display(Markdown(nb._markdown(by_target, ".3f")))
fig = plots.table_heatmap(by_target.rename(columns={"objective": "victim"}), "transfer drop by objective (rows) and target", cmap="magma_r")
written += nb.save_figure(fig, OUT, "transfer_by_target")
plt.show()"""),
    *audit("_transfer"),
    tail("05_transfer"),
])

nb07 = nb([
    ("md", """# 07 — Robustness overview and ranking (Fig. 10)

Four dimensions per victim, **read from the results the other notebooks wrote to the results
store** (no episode is re-run: nAUC and recovery are recomputed from the stored episodes; run
02–04 of the same profile first): full-frame nAUC
(notebook 02), first-half and sparse n = 2 nAUC (03), and mean defense recovery over naive and
adaptive attacks (04; as in the paper, only on the tasks the temporal analysis also covers).
Each dimension is min–max normalised across victims and mapped onto the
observed full-frame nAUC range; the weighted sum (weights 0.55 / 0.15 / 0.15 / 0.15 by default)
ranks the victims.

*What to look at:* whether one victim dominates on every axis or the ranking hinges on the
weights — the radar shows the trade-offs the single score hides."""),
    ("code", '''profile = "quick"  # smoke, quick or paper; the profile whose 02-04 results are ranked
store = None  # results folder; None: $ARB4WM_RESULTS, else results/ in the repository
figures = None  # output folder; None: figures/<profile>/
weights = [0.55, 0.15, 0.15, 0.15]  # full-frame, first-half, sparse every 2nd frame, defense recovery
confidence = 0.95
n_resamples = 1000
seed = 0''', "parameters"),
    setup("07_ranking"),
    ("code", """import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import analysis, plots

frames, exps = nb.load_results(P, ["02_attack_objectives", "03_temporal_modes", "04_defenses"])
full = analysis.nauc_cells(frames["02_attack_objectives"], confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
modes = analysis.nauc_cells(frames["03_temporal_modes"], extra=("mode", "n"), confidence=P.confidence, n_resamples=P.n_resamples, seed=P.seed)
rec = analysis.recovery_cells(frames["04_defenses"])
table = analysis.ranking_table(full, modes, rec, weights=P.weights)
written = nb.save_table(table, OUT, "ranking")
display(Markdown(nb._markdown(table, ".3f")))
# a ragged zoo: which victim has which task, and the ranking on the tasks they all have
written += nb.like_for_like(frames["02_attack_objectives"], [full, modes, rec],
                            lambda *f: analysis.ranking_table(*f, weights=P.weights), OUT, "ranking_common_tasks")"""),
    ("code", """fig = plots.radar(table, analysis.RANKING_DIMENSIONS)
written += nb.save_figure(fig, OUT, "ranking_radar")
plt.show()
print("ranking:", " > ".join(table.victim))"""),
    ("code", """nb.provenance(OUT, "07_ranking", P, written, extra=dict(
    cells={name: [c.key for c in e.cells()] for name, e in exps.items()}))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))"""),
])

nbf.write(nb03, OUT / "03_temporal_modes.ipynb")
nbf.write(nb04, OUT / "04_defenses.ipynb")
nbf.write(nb05, OUT / "05_transfer.ipynb")
nbf.write(nb07, OUT / "07_ranking.ipynb")

nb06 = nb([
    ("md", """# 06 — Policy saliency under attack (Fig. 8, Table 5)

Where in the image does each victim's policy look, and do attacks move that evidence? On a
shared rollout of reacher-easy (every victim sees the same frames, driven by the first victim's
policy) we take the 20th frame, as the paper does (1-based: the 20th observation, after 19
actions; frame 1 is the reset frame) and compute an **occlusion saliency** map: the change of the policy mean
when an image patch is replaced by a grey square, clean and after a PGD attack (ε = 0.06,
10 steps) with each objective. The yellow dot is the target, projected from the simulator's own
target position into the camera image.

**Table 5** condenses the maps: *Target Ratio* (saliency mass inside the target disk; higher =
target-centred), *Center Distance* (saliency centroid to target, pixels; lower = better) and
normalised *Entropy* (1 = uniform; lower = concentrated). *What to look at:* an attack that
leaves the frame visually unchanged but drags the evidence away from the target. One frame of one
seed is an illustration, not a statistic — the `paper` profile is the same single-frame study.
The `quick` profile runs on reacher-easy with the victims the shipped zoo holds there (a task
without a target, such as cartpole-balance in `smoke`, leaves Target Ratio and Center Distance
undefined, NaN, and reports only Entropy)."""),
    ("code", '''profile = "quick"  # smoke, quick or paper; names the output folder figures/<profile>/
victims = ["dreamer", "r2dreamer", "infonce", "dreamerpro"]
task = "dmc/reacher-easy"  # the paper's saliency task
pairs = "available"  # available: only the victims with a checkpoint for the task; all: every one
checkpoints = "zoo"  # zoo: the shipped victims; or a path template with {agent} and {task_slug}
figures = None  # output folder; None: figures/<profile>/
seed = 20  # the shared rollout's episode seed
frame = 20  # the observation whose saliency is computed, 1-based (the paper's 20th frame); 1 is the reset frame
objectives = ["policy_divergence", "policy_entropy", "dynamics_consistency", "value_suppression", "latent_drift"]
eps = 0.06  # PGD budget, L-inf on the 0-1 pixel scale
steps = 10  # PGD iterations, step size eps / steps
patch = 8  # occluding square, pixels
stride = 4  # occlusion stride, pixels
fill = 0.5  # occluding value, grey
attack_seed = 0  # seed of the attack's random start''', "parameters"),
    setup("06_saliency"),
    ("code", """import matplotlib.pyplot as plt
from IPython.display import Markdown, display
from arb4wm import saliency, plots

victims = nb.victims(P, P.task)
study = saliency.saliency_study(victims, P.task, seed=P.seed, frame=P.frame, objectives=list(P.objectives),
                                eps=P.eps, steps=P.steps, patch=P.patch, stride=P.stride, fill=P.fill,
                                attack_seed=P.attack_seed)
target = study["rollout"]["target"]
print("target:", "none on this task (Target Ratio and Center Distance are undefined)" if target is None
      else "row %.1f, col %.1f, radius %.1f px" % target)
print("every map sums to 1:", all(abs(m.sum() - 1) < 1e-9 for m in study["maps"].values()))"""),
    ("code", """fig = plots.saliency_grid(study, list(victims), ["clean"] + list(P.objectives))
written = nb.save_figure(fig, OUT, "saliency_frame%d" % P.frame)
plt.show()"""),
    ("md", "## Table 5 — saliency metrics"),
    ("code", """written += nb.save_table(study["metrics"], OUT, "saliency_metrics")
table5 = saliency.table5(study["metrics"])
written += nb.save_table(table5, OUT, "table5_saliency")
display(Markdown(nb._markdown(table5, ".3f")))"""),
    ("code", """nb.provenance(OUT, "06_saliency", P, written, extra=dict(target=study["rollout"]["target"]))
print("wrote", ", ".join(sorted(written)), "to", nb.shown(nb.final_dir(OUT)))"""),
])
nbf.write(nb06, OUT / "06_saliency.ipynb")

nb08 = nb([
    ("md", """# 08 — Robustness testing interface (Fig. 9)

Configure an attack on the left and press **Run**: the clean and the attacked rollout of the
first seed replay side by side (one play/scrub control drives both, the amplified perturbation is
the third view), the per-step reward and internal diagnostics sit under them with the attacked
steps shaded, and the safety report on the right gives the clean and attacked scores with 95%
intervals over the seeds, the robustness score (nAUC) when an ε grid is set, recovery and
adaptive gap when a defense is chosen, and findings computed from the data. **Save report**
writes a self-contained HTML file (figures and replay embedded, the replay also as a GIF) under
`figures/<profile>/reports/`. Every number comes from `arb4wm.evaluate`.

Serve it as a standalone page with `arb4wm ui`. Run headless (papermill) with `autorun` and
`save_report` set, as the smoke profile does."""),
    ("code", '''profile = "quick"  # smoke, quick or paper; reports go to figures/<profile>/reports/
config = {}  # UIConfig fields to preload, e.g. {"victim": "r2dreamer", "eps": 0.04}
autorun = False  # press Run once the app is shown
save_report = False  # then press Save report
figures = None  # output folder; None: figures/<profile>/''', "parameters"),
    setup("08_testing_interface", show=False),
    ("code", """from IPython.display import display
from arb4wm import ui

app = ui.TestingApp(config=ui.UIConfig(**P.config), presets=ui.presets(), report_dir=OUT / "reports")
display(app.widget)"""),
    ("code", """written = []
if P.autorun:
    report = app.run()
    assert report is not None, app.status.value
    print("clean", round(report.clean["score"], 3), "attacked", round(report.attacked["score"], 3))
    if P.save_report:
        path = app.save()
        written += [str(path.relative_to(OUT)), str(path.with_suffix(".gif").relative_to(OUT))]
        print("report:", nb.shown(path))
if P.autorun:  # a headless run records its provenance; interactive use (arb4wm ui) writes nothing
    _ = nb.provenance(OUT, "08_testing_interface", P, written)"""),
])
nbf.write(nb08, OUT / "08_testing_interface.ipynb")

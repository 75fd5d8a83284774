"""Write params/<profile>/<notebook>.yaml for every notebook: the YAMLs are generated, edit this file.

    python tools/make_params.py [--out DIR] [--victims A,B,..] [--tasks T1,T2] [--transfer-task T]
                                [--saliency-task T]

The defaults describe what the shipped zoo holds (`arb4wm zoo`); the first two victims and the
first task feed the smoke profile. tests/test_generated.py checks that the committed YAMLs are
exactly what this writes with the defaults.
"""
import argparse
from pathlib import Path

import yaml

from arb4wm.envs import TASKS

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "params")
ap.add_argument("--victims", default="r2dreamer,dreamer,dreamerpro,infonce")
ap.add_argument("--tasks", default="dmc/cartpole-balance,dmc/reacher-easy")
ap.add_argument("--transfer-task", default="dmc/cartpole-balance")
ap.add_argument("--saliency-task", default="dmc/reacher-easy")
args = ap.parse_args()
ZOO_VICTIMS = args.victims.split(",")
ZOO_TASKS = args.tasks.split(",")
TRANSFER_TASK = args.transfer_task
SAL_TASK = args.saliency_task
AG = ["dreamer", "r2dreamer", "infonce", "dreamerpro"]
OBJ = ["policy_divergence", "policy_entropy", "value_suppression", "latent_drift", "dynamics_consistency", "random"]
ROOT = args.out
HEAD = {"smoke": "# smoke profile (CI): the smallest run that executes every cell of the notebook\n",
        "quick": "# quick profile: the shipped tiny zoo on 2 CPU cores (arb4wm reproduce, the README's main job)\n",
        "paper": "# paper profile: the paper's full grid; needs paper-preset checkpoints (GPU) and a Ray cluster\n"}
base = {
 "smoke": dict(victims=ZOO_VICTIMS[:2], tasks=ZOO_TASKS[:1], pairs="all", seeds=[20, 21], episode_frames=16,
               checkpoints="zoo", store=None, figures=None, executor="local", workers=0,
               confidence=0.95, n_resamples=200, seed=0),
 "quick": dict(victims=ZOO_VICTIMS, tasks=ZOO_TASKS, pairs="available", seeds=list(range(20, 30)), episode_frames=None,
               checkpoints="zoo", store=None, figures=None, executor="local", workers=2,
               confidence=0.95, n_resamples=2000, seed=0),
 "paper": dict(victims=AG, tasks=list(TASKS), pairs="all", seeds=list(range(20, 40)), episode_frames=None,
               checkpoints="runs/paper/{agent}-{task_slug}/checkpoint.pt", store=None, figures=None,
               executor="ray", workers=0, confidence=0.95, n_resamples=2000, seed=0),
}
quick_attack = dict(seeds=list(range(20, 25)), episode_frames=100)
nbs = {
 "01_clean_performance": {"smoke": {}, "quick": {}, "paper": {}},
 "02_attack_objectives": {
   "smoke": dict(objectives=["policy_divergence", "random"], optimizers=["fgsm"], eps=[0.0, 0.04]),
   "quick": dict(quick_attack, objectives=OBJ, optimizers=["fgsm", "pgd"], eps=[0.0, 0.04, 0.08]),
   "paper": dict(objectives=OBJ, optimizers=["fgsm", "pgd"], eps=[0.0, 0.02, 0.04, 0.08, 0.12, 0.16])},
 "03_temporal_modes": {
   "smoke": dict(objectives=["latent_drift"], optimizers=["fgsm"], eps=[0.0, 0.04],
                 modes=["full", "first_half", "second_half", "sparse:2", "timed:2"],
                 drift_objective="latent_drift",
                 drift_optimizer="fgsm", drift_eps=0.04),
   "quick": dict(quick_attack, objectives=["latent_drift", "random"],
                 optimizers=["fgsm"], eps=[0.0, 0.08],
                 modes=["full", "first_half", "second_half", "sparse:2", "sparse:4", "sparse:6",
                        "timed:2", "timed:6"],
                 drift_objective="latent_drift", drift_optimizer="fgsm", drift_eps=0.08),
   "paper": dict(tasks=["dmc/reacher-easy", "dmc/walker-walk", "dmc/cartpole-balance", "dmc/finger-turn-easy"],
                 objectives=OBJ, optimizers=["fgsm", "pgd"], eps=[0.0, 0.04, 0.08, 0.12],
                 modes=["full", "first_half", "second_half", "sparse:2", "sparse:4", "sparse:6",
                        "timed:2", "timed:4", "timed:6"],
                 drift_objective="latent_drift", drift_optimizer="pgd", drift_eps=0.08)},
 "04_defenses": {
   "smoke": dict(objectives=["policy_divergence", "random"], optimizers=["fgsm"], eps=[0.0, 0.04],
                 defenses=["jpeg", "median", "noise"], adaptive=[False, True]),
   "quick": dict(quick_attack, objectives=["policy_divergence", "random"], optimizers=["fgsm"],
                 eps=[0.0, 0.08], defenses=["jpeg", "median", "noise"], adaptive=[False, True]),
   # the paper's "eight representative tasks" are not listed; its four temporal DMC tasks (which
  # the ranking's defense dimension uses) and four MetaWorld tasks, Plate Slide Back included
  "paper": dict(tasks=["dmc/reacher-easy", "dmc/walker-walk", "dmc/cartpole-balance", "dmc/finger-turn-easy",
                       "metaworld/plate-slide-back", "metaworld/reach", "metaworld/window-open",
                       "metaworld/button-press"],
                objectives=OBJ, optimizers=["fgsm", "pgd"], eps=[0.0, 0.02, 0.04, 0.08, 0.12, 0.16],
                 defenses=["jpeg", "median", "noise"], adaptive=[False, True])},
 "05_transfer": {
   "smoke": dict(tasks=[TRANSFER_TASK], objectives=["policy_divergence"], optimizers=["mifgsm"], eps=[0.0, 0.04]),
   "quick": dict(quick_attack, tasks=[TRANSFER_TASK], objectives=["policy_divergence"],
                 optimizers=["mifgsm"], eps=[0.0, 0.08]),
   "paper": dict(tasks=["dmc/reacher-easy"], objectives=OBJ[:-1], optimizers=["mifgsm"],
                 eps=[0.0, 0.02, 0.04, 0.08, 0.12, 0.16])},
}
CONVERGENCE = {"smoke": 1, "quick": 2, "paper": 8}  # curves rerun at twice the iterations (audit check 7)
for name, profiles in nbs.items():
    for prof, extra in profiles.items():
        d = {**base[prof], **extra}
        if name != "01_clean_performance":
            d["convergence"] = CONVERGENCE[prof]
        (ROOT / prof).mkdir(parents=True, exist_ok=True)
        (ROOT / prof / f"{name}.yaml").write_text(HEAD[prof] + yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=200))
for prof in base:
    d = dict(victims=base[prof]["victims"], task={"paper": "dmc/reacher-easy", "smoke": ZOO_TASKS[0]}.get(prof, SAL_TASK),
             pairs=base[prof]["pairs"],
             checkpoints=base[prof]["checkpoints"], figures=None, seed=20,
             frame=4 if prof == "smoke" else 20,
             objectives=(["policy_divergence"] if prof == "smoke" else OBJ[:-1]),
             eps=0.06, steps=2 if prof == "smoke" else 10, patch=8, stride=8 if prof == "smoke" else 4,
             fill=0.5, attack_seed=0)
    (ROOT / prof / "06_saliency.yaml").write_text(HEAD[prof] + yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=200))
for prof in base:
    d = dict(store=None, figures=None, weights=[0.55, 0.15, 0.15, 0.15], confidence=0.95,
             n_resamples=200 if prof == "smoke" else 1000, seed=0)
    (ROOT / prof / "07_ranking.yaml").write_text(HEAD[prof] + yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=200))

ui_base = dict(victim=ZOO_VICTIMS[0], task=ZOO_TASKS[0], objective="policy_divergence", mode="first_half")
ui = {"smoke": dict(config=dict(ui_base, optimizer="fgsm", eps=0.04, steps=1, seeds="20-21", episode_frames=16),
                    autorun=True, save_report=True, figures=None),
      "quick": dict(config=dict(ui_base, optimizer="pgd", eps=0.04, steps=10, seeds="20-24", episode_frames=200,
                                eps_grid="0, 0.02, 0.04"), autorun=True, save_report=True, figures=None),
      "paper": dict(config=dict(ui_base, victim="r2dreamer", task="dmc/reacher-easy", optimizer="pgd", eps=0.04,
                                steps=10, seeds="20-39", episode_frames=0, eps_grid="0, 0.02, 0.04, 0.08, 0.12, 0.16"),
                    autorun=False, save_report=False, figures=None)}
for prof, d in ui.items():
    (ROOT / prof / "08_testing_interface.yaml").write_text(HEAD[prof] + yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=200))

"""Write tests/fixtures/r2dreamer/ from the R2-Dreamer reference fixture (see its README).

    python tools/make_r2dreamer_fixtures.py SOURCE_DIR   # the folder with r2dreamer/, dreamer/, ...

The r2dreamer variant is copied whole (latest.pt exactly as the reference wrote it, optimizer
state included); for dreamer, infonce and dreamerpro only the weights are kept
(``{"agent_state_dict": ...}`` re-saved with torch.save; the optimizer state, two moments per
parameter, would triple the size). config.yaml and outputs.npz are copied as they are.
"""
import shutil
import sys
from pathlib import Path

import torch

SRC = Path(sys.argv[1])
DST = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "r2dreamer"
for variant in ("r2dreamer", "dreamer", "infonce", "dreamerpro"):
    out = DST / variant
    out.mkdir(parents=True, exist_ok=True)
    for name in ("config.yaml", "outputs.npz"):
        shutil.copyfile(SRC / variant / name, out / name)
    if variant == "r2dreamer":
        shutil.copyfile(SRC / variant / "latest.pt", out / "latest.pt")
    else:
        ck = torch.load(SRC / variant / "latest.pt", map_location="cpu", weights_only=True)
        torch.save({"agent_state_dict": ck["agent_state_dict"]}, out / "latest.pt")
    print(variant, sum(f.stat().st_size for f in out.iterdir()) / 1e6, "MB")

"""How far two runs' tables are apart: every CSV table the two figure folders share, compared
cell by cell.

    python tools/compare_figures.py FIGURES_A FIGURES_B [--tol 0]

For each table: identical, or the largest absolute difference over its numeric cells (and
where), and the text cells that differ (a winner's name, say). Use it to check regenerated
figures against the committed ones (`figures/quick/`): closed-loop scores depend on float
rounding, so on another CPU they can move in the third decimal (docs/guide.md, "Across machines").
Exits 1 when a table differs by more than --tol or in its text, or has another shape.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd


def compare(a: Path, b: Path) -> list[dict]:
    """One record per CSV present in both folders: ``table``, ``status`` (identical, numbers,
    text or shape), ``max_abs`` (largest numeric difference, NaN if none), ``where`` and
    ``text`` (the differing text cells, up to three)."""
    rows = []
    for path in sorted(Path(a).glob("*.csv")):
        other = Path(b) / path.name
        if not other.exists():
            continue
        x, y = pd.read_csv(path), pd.read_csv(other)
        rec = dict(table=path.stem, status="identical", max_abs=0.0, where="", text="")
        if path.read_bytes() == other.read_bytes():
            rows.append(rec)
            continue
        if x.shape != y.shape or list(x.columns) != list(y.columns):
            rows.append(dict(rec, status="shape", max_abs=np.nan,
                             where=f"{x.shape} vs {y.shape}"))
            continue
        num = [c for c in x.columns if pd.api.types.is_numeric_dtype(x[c])
               and pd.api.types.is_numeric_dtype(y[c])]
        if num:
            d = (x[num].astype(float) - y[num].astype(float)).abs()
            both_nan = x[num].isna() & y[num].isna()
            d = d.mask(both_nan, 0.0).fillna(np.inf)  # NaN on one side only: a difference
            r, c = np.unravel_index(int(np.argmax(d.to_numpy())), d.shape)
            rec.update(max_abs=float(d.to_numpy()[r, c]), where=f"row {r}, {num[c]}",
                       status="numbers")
        texts = [c for c in x.columns if c not in num]
        diffs = [f"row {i}, {c}: {x.at[i, c]!r} vs {y.at[i, c]!r}" for c in texts
                 for i in x.index if not (pd.isna(x.at[i, c]) and pd.isna(y.at[i, c]))
                 and x.at[i, c] != y.at[i, c]]
        if diffs:
            rec.update(status="text", text="; ".join(diffs[:3])
                       + (f" (+{len(diffs) - 3} more)" if len(diffs) > 3 else ""))
        rows.append(rec)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--tol", type=float, default=0.0, help="largest numeric difference allowed")
    args = ap.parse_args(argv)
    for folder in (args.a, args.b):
        if not folder.is_dir():
            raise SystemExit(f"{folder}: not a folder")
    rows = compare(args.a, args.b)
    if not rows:
        raise SystemExit(f"{args.a} and {args.b} share no CSV table")
    bad = 0
    for r in rows:
        line = f"{r['table']:<34} {r['status']:<9}"
        if r["status"] in ("numbers", "text"):
            line += f" max |diff| {r['max_abs']:.4g} ({r['where']})"
        if r["status"] == "shape":
            line += f" {r['where']}"
        if r["text"]:
            line += f"; text: {r['text']}"
        print(line)
        bad += r["status"] in ("shape", "text") or r["max_abs"] > args.tol
    same = sum(r["status"] == "identical" for r in rows)
    print(f"{same} of {len(rows)} tables identical; {bad} beyond --tol {args.tol}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

"""Per robot index, for each fleet folder given: the median Jacobian error of the robot's first
iteration and over its whole run (iterations.csv), shared against separate models."""
import csv
import json
import statistics
import sys
from pathlib import Path

for folder in map(Path, sys.argv[1:]):
    rows = json.loads((folder / "fleet.json").read_text())["rows"]
    print(f"{folder.name}")
    print("| robot | first-iteration Jacobian error, shared | separate | run-mean error, shared | separate |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    robots = sorted({r["robot"] for r in rows})
    for k in robots:
        cells = []
        for which in ("first", "mean"):
            for mode in ("shared", "separate"):
                vals = []
                for r in rows:
                    if r["robot"] != k or r["models"] != mode:
                        continue
                    p = folder / mode / f"run-{r['run']}" / f"robot-{k}" / "iterations.csv"
                    errs = [float(x["jacobian_error"]) for x in csv.DictReader(p.open())]
                    vals.append(errs[0] if which == "first" else statistics.fmean(errs))
                cells.append(f"{statistics.median(vals):.3f}")
        print(f"| {k} | {cells[0]} | {cells[1]} | {cells[2]} | {cells[3]} |")
    print()

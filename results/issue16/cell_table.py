#!/usr/bin/env python3
"""Per-cell stage-1 / stage-2 table of `coordinator experiment` output directories.

    python3 results/issue16/cell_table.py results/issue16/grid3 [results/issue16/grid2 …]

One row per cell and policy (final, and the validation-selected one where the cell has it):
stage-1 NC, DAC, TTC, EP, goal, collision (at fault), off-road from its bench.json, whether it
meets the five issue #15 targets (NC ≥ 97, DAC ≥ 97, TTC ≥ 90, goal ≥ 80%, off-road ≤ 3%),
stage-2 NC and goal, and where the λ / p_B schedules ended (metrics.csv).
"""
import csv
import json
import sys
from pathlib import Path


def targets(r):
    return r["nc"] >= 97 and r["dac"] >= 97 and r["ttc"] >= 90 and r["goal"] >= 80 and r["off_road"] <= 3


def end_of_schedule(cell):
    m = cell / "metrics.csv"
    if not m.exists():
        m = cell / "run" / "metrics.csv"
    if not m.exists():
        return "—"
    rows = [r for r in csv.DictReader(open(m)) if r.get("lambda")]
    if not rows:
        return "—"
    last = rows[-1]
    prog = last.get("schedule_progress") or "—"
    return f"{float(last['lambda']):.2f} / {float(last['p_buffer']):.2f} / {prog[:4]}"


def main(dirs):
    print("| grid | cell | policy | NC | DAC | TTC | EP | goal | collision (at fault) | off-road | all five? | S2 NC | S2 goal | λ / p_B / clock at the end |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for d in dirs:
        for cell in sorted(Path(d, "cells").iterdir()):
            for name, path in (("final", cell / "bench.json"), ("selected", cell / "selected" / "bench.json")):
                if not path.exists():
                    continue
                b = json.load(open(path))
                s1, s2 = b["stage1"]["report"], b["stage2"]["report"]
                print(
                    f"| {Path(d).name} | {cell.name} | {name} v{b['policy_version']} | {s1['nc']:.1f} | {s1['dac']:.1f} | "
                    f"{s1['ttc']:.1f} | {s1['ep']:.1f} | {s1['goal']:.1f} | {s1['collision']:.1f} ({s1['collision_at_fault']:.1f}) | "
                    f"{s1['off_road']:.1f} | {'**yes**' if targets(s1) else 'no'} | {s2['nc']:.1f} | {s2['goal']:.1f} | "
                    f"{end_of_schedule(cell) if name == 'final' else ''} |"
                )


if __name__ == "__main__":
    main(sys.argv[1:] or ["results/issue16/grid3"])

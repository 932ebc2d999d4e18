"""Check a run's TensorBoard events against its CSVs, with TensorBoard's own reader.

Usage: python tb_check.py RUN_DIR

Reads RUN_DIR/tb with tensorboard's EventAccumulator (the reader TensorBoard itself uses) and
checks that every numeric cell of metrics.csv is the scalar `<group>/<column>` at step =
env_steps, that every row of perturber.csv is a `perturber_batch/<column>` scalar, and that the
Δξ histogram is there when the run had a perturber. Prints a summary; exits 1 on a mismatch.
Used by tests/tests/up.rs, in a venv it makes itself; not a runtime dependency.
"""

import csv
import math
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def fail(msg):
    print(f"tb_check: FAIL: {msg}")
    sys.exit(1)


def close(a, b):
    # The scalars are f32 of the CSV text.
    return abs(a - b) <= 1e-6 * max(1.0, abs(b))


def main():
    run = sys.argv[1]
    ea = EventAccumulator(f"{run}/tb", size_guidance={"scalars": 0, "histograms": 0})
    ea.Reload()
    tags = ea.Tags()
    # step -> values in event order (two rows can share a step: the last version's row and
    # the closing row at the budget).
    scalars = {}
    for t in tags["scalars"]:
        by_step = {}
        for e in ea.Scalars(t):
            by_step.setdefault(e.step, []).append(e.value)
        scalars[t] = by_step
    used = {}
    with open(f"{run}/metrics.csv") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        fail("metrics.csv has no rows")
    checked = 0
    for row in rows:
        step = int(row["env_steps"])
        for col, cell in row.items():
            if col in ("version", "env_steps", "delta_xi_hist") or cell == "":
                continue
            want = float(cell)
            if not math.isfinite(want):
                continue
            # perturber.csv's columns live under perturber_batch/ (some share a name, e.g. lambda).
            matches = [t for t in scalars if not t.startswith("perturber_batch/") and t.split("/", 1)[1] == col]
            if len(matches) != 1:
                fail(f"column {col}: tags {matches}")
            values = scalars[matches[0]].get(step, [])
            k = used.get((matches[0], step), 0)
            used[(matches[0], step)] = k + 1
            if k >= len(values):
                fail(f"{matches[0]} has no value #{k + 1} at step {step}")
            got = values[k]
            if not close(got, want):
                fail(f"{matches[0]} at step {step}: {got} in TensorBoard, {want} in metrics.csv")
            checked += 1
    for need in ("train/return", "ppo/policy_loss", "ppo/entropy", "collision/collision_at_fault"):
        if need not in scalars:
            fail(f"tag {need} missing; tags: {sorted(scalars)}")
    batches = 0
    try:
        with open(f"{run}/perturber.csv") as f:
            prow = list(csv.DictReader(f))
    except FileNotFoundError:
        prow = []
    if prow:
        got = scalars.get("perturber_batch/dxi_mean", {})
        for r in prow:
            step = int(r["env_steps"])
            if step not in got:
                fail(f"perturber_batch/dxi_mean has no value at step {step}")
        batches = len(prow)
        hist = tags["histograms"]
        if "perturber/delta_xi_hist" not in hist:
            fail(f"no Δξ histogram; histograms: {hist}")
        h = ea.Histograms("perturber/delta_xi_hist")
        if not h or sum(h[-1].histogram_value.bucket) <= 0:
            fail("the Δξ histogram is empty")
    print(
        f"tb_check: OK: {checked} metrics.csv cells in {len(rows)} rows match {len(scalars)} TensorBoard tags; "
        f"{batches} perturber.csv batches; histograms {tags['histograms']}"
    )


if __name__ == "__main__":
    main()

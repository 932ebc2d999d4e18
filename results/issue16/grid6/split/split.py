"""Stage 2 taken apart: its object part (every object's δv, δt; the ego unperturbed) and its
ego part (the ego's δs, δd, δψ, δv; no object perturbed), to see which part a method's stage-2
failures come from.

  python3 split.py make STAGE2_JSONL OUT_DIR
      writes OUT_DIR/obj_only.jsonl and OUT_DIR/ego_only.jsonl (same scenes, same order)
  for c in GRID/cells/*; do for p in obj_only ego_only; do
      coordinator bench --policy $c/policy-final.safetensors --stage2 OUT_DIR/$p.jsonl \
          --out OUT_DIR/$(basename $c)-$p; done; done
  python3 split.py table GRID OUT_DIR > split.md
      the mean over seeds ± 95% t-interval of each method's stage-2 metrics under the full z
      (the cell's own bench.json), the object part and the ego part, overall and per family.

NC·DAC is the per-episode product (0 for an at-fault collision or leaving the road): stage-2
episodes end at off-road, so an ego that leaves the road early cannot collide later and NC
alone rewards leaving the road.
"""
import json, math, os, statistics as st, sys

KEYS = [("nc", "NC"), ("dac", "DAC"), ("ttc", "TTC"), ("goal", "goal"),
        ("collision_at_fault", "at-fault coll."), ("off_road", "off-road")]
PARTS = [("full z", None), ("objects only", "obj_only"), ("ego only", "ego_only")]


def make(stage2, out):
    os.makedirs(out, exist_ok=True)
    lines = [json.loads(l) for l in open(stage2) if l.strip()]
    still = {"ds_m": 0.0, "dd_m": 0.0, "dpsi_rad": 0.0, "dv_mps": 0.0}
    with open(os.path.join(out, "obj_only.jsonl"), "w") as f:
        for d in lines:
            f.write(json.dumps({**d, "z": {"objects": d["z"]["objects"], "ego": still}}) + "\n")
    with open(os.path.join(out, "ego_only.jsonl"), "w") as f:
        for d in lines:
            f.write(json.dumps({**d, "z": {"objects": [], "ego": d["z"]["ego"]}}) + "\n")
    print(f"wrote {len(lines)} scenes to {out}/obj_only.jsonl and {out}/ego_only.jsonl")


def ci(xs):
    if len(xs) < 2:
        return f"{xs[0]:.1f}"
    t = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776}[len(xs)]
    return f"{st.mean(xs):.1f} ± {t * st.stdev(xs) / math.sqrt(len(xs)):.1f}"


def table(grid, out):
    cells = sorted(os.listdir(os.path.join(grid, "cells")))
    methods = list(dict.fromkeys(c.rsplit("-s", 1)[0] for c in cells))
    eps = {}  # (method, part) -> [per-seed list of episodes]
    for c in cells:
        m = c.rsplit("-s", 1)[0]
        for part, p in PARTS:
            f = os.path.join(grid, "cells", c, "bench.json") if p is None else os.path.join(out, f"{c}-{p}", "bench.json")
            eps.setdefault((m, part), []).append(json.load(open(f))["stage2"]["report"]["per_episode"])
    families = sorted({e["scene_id"].split("/")[1] for seeds in eps.values() for s in seeds for e in s})

    def metric(es, k):
        if k == "nc_dac":
            return 100 * st.mean(e["nc"] * e["dac"] for e in es)
        if k == "collision_at_fault":
            return 100 * st.mean(bool(e["collided"] and e["at_fault"]) for e in es)
        return 100 * st.mean(float(e[k]) for e in es)

    cols = KEYS + [("nc_dac", "NC·DAC")]
    print("# Stage 2 taken apart (final policies)\n")
    print("Mean over seeds ± 95% t-interval; 500 scenes per seed and part.\n")
    print("| config | stage-2 z | seeds | " + " | ".join(n for _, n in cols) + " |")
    print("|---|---|---|" + "---|" * len(cols))
    for part, _ in PARTS:
        for m in methods:
            seeds = eps[(m, part)]
            print(f"| {m} | {part} | {len(seeds)} | " + " | ".join(ci([metric(s, k) for s in seeds]) for k, _ in cols) + " |")
    for key, name in [("nc", "NC"), ("off_road", "off-road")]:
        print(f"\n## {name} per family\n")
        print("| family | stage-2 z | " + " | ".join(methods) + " |")
        print("|---|---|" + "---|" * len(methods))
        for fam in families:
            for part, _ in PARTS:
                row = [ci([metric([e for e in s if e["scene_id"].split("/")[1] == fam], key) for s in eps[(m, part)]]) for m in methods]
                print(f"| {fam} | {part} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "make":
        make(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 4 and sys.argv[1] == "table":
        table(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)

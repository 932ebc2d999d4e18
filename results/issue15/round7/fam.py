#!/usr/bin/env python3
"""Per-family goal / TTC / collision / EP (%) from eval JSON files (per_episode, scene_id gen/<family>/<seed>)."""
import json, sys, collections
for path in sys.argv[1:]:
    d = json.load(open(path))
    fam = collections.defaultdict(list)
    for e in d["per_episode"]:
        parts = e["scene_id"].split("/")
        fam[parts[1] if parts[0] == "gen" else parts[0]].append(e)
    cells = []
    for f in sorted(fam):
        es = fam[f]; n = len(es)
        g = 100 * sum(e["goal"] for e in es) / n
        t = 100 * sum(e["ttc"] for e in es) / n
        c = 100 * sum(e["collided"] for e in es) / n
        ep = 100 * sum(e["ep"] for e in es) / n
        cells.append(f"{f} {g:.0f}/{t:.0f}/{c:.0f}/EP{ep:.0f}")
    print(f"{path}: v{d['policy_version']} NC {d['nc']:.1f} TTC {d['ttc']:.1f} goal {d['goal']:.1f} | " + ", ".join(cells))

#!/usr/bin/env python3
"""What buffer B of each perturbing cell holds, and whether a careful driver survives it.

    python3 results/issue16/grid2/b_analysis.py [--actor target/release/actor] CELL_DIR...

For each cell (results/issue16/grid2/cells/<config>-s<seed>, whose run/ holds buffer.jsonl):
  - per family: B's share, the mean Δξ and ξ of the perturbed rollout, and the mean *signed*
    z: the objects' δv (clock scale) and δt (s), the ego's δs (m) and δv (m/s);
  - the IDM reference driver (`actor eval --driver idm`, reactive traffic, off-road ends the
    episode) on B's scenes, each once with its highest-Δξ z, and on the same scenes with z = 0:
    collision and goal per family.
Only the standard library; the IDM runs take about a second each.
"""
import argparse, collections, json, os, statistics as st, subprocess, tempfile

FAMS = ["car_following", "cut_in", "merge", "intersection", "pedestrian_crossing"]
ZERO = {"objects": [], "ego": {"ds_m": 0.0, "dd_m": 0.0, "dpsi_rad": 0.0, "dv_mps": 0.0}}


def idm(actor, lines, tmp, tag):
    path = os.path.join(tmp, f"{tag}.jsonl")
    with open(path, "w") as f:
        f.writelines(json.dumps(l) + "\n" for l in lines)
    out = os.path.join(tmp, f"{tag}.json")
    subprocess.run([actor, "eval", "--driver", "idm", "--perturbed", path, "--traffic", "reactive",
                    "--offroad-ends-episode", "--threads", "1", "--out", out], check=True, capture_output=True)
    d = json.load(open(out))
    fam = collections.defaultdict(list)
    for e in d["per_episode"]:
        fam[e["scene_id"].split("/")[1]].append(e)
    per = {f: (100 * sum(e["collided"] for e in es) / len(es), 100 * sum(e["goal"] for e in es) / len(es))
           for f, es in fam.items()}
    return d, per


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actor", default="target/release/actor")
    ap.add_argument("cells", nargs="+")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="tpsp-b-")
    for cell in a.cells:
        rows = [json.loads(l) for l in open(os.path.join(cell, "run", "buffer.jsonl")) if l.strip()]
        best = {}
        for r in rows:
            if r["scene_id"] not in best or r["dxi"] > best[r["scene_id"]]["dxi"]:
                best[r["scene_id"]] = r
        print(f"\n## {os.path.basename(cell.rstrip('/'))}: {len(rows)} entries of B, {len(best)} scenes\n")
        print("| family | share | Δξ | ξ perturbed | objects δv | objects δt (s) | ego δs (m) | ego δv (m/s) |")
        print("|---|---|---|---|---|---|---|---|")
        fam = collections.defaultdict(list)
        for r in rows:
            fam[r["scene_id"].split("/")[1]].append(r)
        for f in FAMS:
            rs = fam.get(f, [])
            if not rs:
                continue
            objs = [o for r in rs for o in r["z"]["objects"]]
            print(f"| {f} | {100 * len(rs) / len(rows):.1f}% | {st.mean(r['dxi'] for r in rs):.3f} | "
                  f"{st.mean(r['xi_per'] for r in rs):.3f} | {st.mean(o['dv'] for o in objs):+.3f} | "
                  f"{st.mean(o['dt_s'] for o in objs):+.2f} | {st.mean(r['z']['ego']['ds_m'] for r in rs):+.2f} | "
                  f"{st.mean(r['z']['ego']['dv_mps'] for r in rs):+.2f} |")
        scenes = [s for s in sorted(best) if s.startswith("gen/")]
        d0, p0 = idm(a.actor, [{"scene": s, "z": ZERO} for s in scenes], tmp, "org")
        d1, p1 = idm(a.actor, [{"scene": s, "z": best[s]["z"]} for s in scenes], tmp, "per")
        print(f"\nIDM driver on these scenes (collision % / goal %): as drawn NC {d0['nc']:.1f}, collision "
              f"{d0['collision']:.1f}, goal {d0['goal']:.1f}; with B's z NC {d1['nc']:.1f}, collision {d1['collision']:.1f} "
              f"(at fault {d1['collision_at_fault']:.1f}), goal {d1['goal']:.1f}. Per family, as drawn → with z: "
              + ", ".join(f"{f} {p0[f][0]:.0f}/{p0[f][1]:.0f} → {p1[f][0]:.0f}/{p1[f][1]:.0f}" for f in FAMS if f in p0))


if __name__ == "__main__":
    main()

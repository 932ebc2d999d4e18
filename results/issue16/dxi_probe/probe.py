#!/usr/bin/env python3
"""Δξ of small random perturbations, the sim alone (no policy, no learning): for each generated
scene gen/<family>/<seed> (seeds 0..N-1, five families), the ego replays its log (`sim rollout
--policy expert`, default SimConfig: log traffic, spawn clearance 50 m), once as logged and once
with a random z on the (up to) 7 objects nearest the ego at t0 within 50 m, drawn like G_phi's
first proposals: dv = lam*0.5*tanh(N(0, sigma)), dt = lam*2.0*tanh(N(0, sigma)) (z_max 0.5, 2 s),
ego untouched. Prints per family: xi of both rollouts, their difference (dxi), the selected
objects, how many of them were gone at t0, and the mean number of objects within 30 m of the
ego per step. A perturbation that only nudges clocks should leave dxi near 0 and remove none.

  python3 probe.py --sim target/release/sim [--lam 0.2] [--sigma 0.3679] [--seeds 40] [--dt-sign any|neg|zero]
"""
import argparse, collections, json, math, os, random, subprocess, tempfile

ap = argparse.ArgumentParser()
ap.add_argument("--sim", default="target/release/sim")
ap.add_argument("--lam", type=float, default=0.2)
ap.add_argument("--sigma", type=float, default=math.exp(-1))
ap.add_argument("--seeds", type=int, default=40)
ap.add_argument("--dt-sign", choices=["any", "neg", "zero"], default="any")
a = ap.parse_args()
random.seed(1)
fams = ["car_following", "cut_in", "merge", "intersection", "pedestrian_crossing"]
tmp = tempfile.mkdtemp()
O, P, Z = (os.path.join(tmp, f) for f in ("o.json", "p.json", "z.json"))


def near(r, radius=30.0):
    c = [sum(1 for o in s["objects"] if math.hypot(o["x"] - s["ego"]["x"], o["y"] - s["ego"]["y"]) < radius) for s in r["steps"]]
    return sum(c) / len(c)


rows = []
for seed in range(a.seeds):
    for f in fams:
        sc = f"gen/{f}/{seed}"
        subprocess.run([a.sim, "rollout", sc, "--log", O], capture_output=True, check=True)
        o = json.load(open(O))
        ego = o["steps"][0]["ego"]
        d = lambda x: math.hypot(x["x"] - ego["x"], x["y"] - ego["y"])
        sel = sorted([x for x in o["steps"][0]["objects"] if d(x) < 50], key=d)[:7]
        def dt():
            v = a.lam * 2.0 * math.tanh(random.gauss(0, a.sigma))
            return {"any": v, "neg": -abs(v), "zero": 0.0}[a.dt_sign]
        z = {"objects": [{"obj": x["obj"], "dv": a.lam * 0.5 * math.tanh(random.gauss(0, a.sigma)), "dt_s": dt()} for x in sel]}
        json.dump(z, open(Z, "w"))
        subprocess.run([a.sim, "rollout", sc, "--perturb", Z, "--log", P], capture_output=True, check=True)
        p = json.load(open(P))
        gone = {x["obj"] for x in o["steps"][0]["objects"]} - {x["obj"] for x in p["steps"][0]["objects"]}
        rows.append((f, o["xi"], p["xi"], len(sel), len(gone), near(o), near(p)))
print(f"lambda {a.lam}, sigma {a.sigma:.3f}, dt sign {a.dt_sign}, {len(rows)} scenes, sim {a.sim}")
print("family               n  xi_org  xi_per     dxi  selected  gone at t0  within 30 m: org  per")
by = collections.defaultdict(list)
for r in rows:
    by[r[0]].append(r)
for f in fams + ["all"]:
    rs = rows if f == "all" else by[f]
    m = lambda i: sum(r[i] for r in rs) / len(rs)
    print(f"{f:<19} {len(rs):3d}  {m(1):.4f}  {m(2):.4f}  {m(2) - m(1):+.4f}  {m(3):8.1f}  {m(4):10.2f}  {m(5):16.2f}  {m(6):.2f}")

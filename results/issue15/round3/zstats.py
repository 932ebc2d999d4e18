# z statistics of the later half of a buffer.jsonl, per family (issue #15 round 3).
# usage: python3 zstats.py RUN_DIR/buffer.jsonl
import json,sys,collections,statistics as st
rows=[json.loads(l) for l in open(sys.argv[1])]
rows=rows[len(rows)//2:]  # later half
fam=collections.defaultdict(list)
for r in rows: fam[r['scene_id'].split('/')[1]].append(r)
for f,rs in sorted(fam.items()):
    maxdt=[max([o['dt_s'] for o in r['z']['objects']]+[0]) for r in rs]
    mindv=[min([o['dv'] for o in r['z']['objects']]+[0]) for r in rs]
    ego=[r['z']['ego'] for r in rs]
    print(f"{f:20s} n={len(rs):4d} dxi={st.mean(r['dxi'] for r in rs):.3f} max_dt: mean {st.mean(maxdt):.2f} frac>0.5s {sum(d>0.5 for d in maxdt)/len(rs):.2f} | min_dv mean {st.mean(mindv):.2f} frac<-0.2 {sum(d<-0.2 for d in mindv)/len(rs):.2f} | ego ds {st.mean(e['ds_m'] for e in ego):.2f} dv {st.mean(e['dv_mps'] for e in ego):.2f} dd {st.mean(abs(e['dd_m']) for e in ego):.2f}")

# usage: python3 earlyprobe.py ACTOR_BINARY RUN/buffer.jsonl POLICY.safetensors N  (issue #15 round 4)
# Early-collision probe: for buffer-B entries of a run, roll the scene out greedily under one
# policy as drawn and as perturbed (actor render), and count collisions in the first steps.
import json,subprocess,sys,random,collections
actor,buf,policy,n=sys.argv[1],sys.argv[2],sys.argv[3],int(sys.argv[4])
rows=[json.loads(l) for l in open(buf) if l.strip()]
rows=rows[len(rows)//2:]
random.seed(1); rows=random.sample(rows,min(n,len(rows)))
st=collections.defaultdict(lambda: collections.Counter())
for r in rows:
    fam=r['scene_id'].split('/')[1]
    json.dump(r['z'],open('/tmp/probe/z.json','w'))
    o=subprocess.run([actor,'render','--policy',policy,'--scene',r['scene_id'],'--z','/tmp/probe/z.json','--out','/tmp/probe/x.png','--traffic','reactive'],capture_output=True,text=True,check=True)
    s=json.loads(o.stdout)
    for side in ('org','per'):
        out=s['outcome_'+side]; kind=out.split(' at ')[0]; k=int(out.split()[-1])
        c=st[fam]; c[side+'_n']+=1
        if kind=='collision': c[side+'_coll']+=1
        if kind=='collision' and k<=5: c[side+'_coll_le5']+=1
        if kind=='goal': c[side+'_goal']+=1
    c['ego_ds_gt2']+= r['z']['ego']['ds_m']>2
for fam,c in sorted(st.items()): print(fam,dict(c))
tot=collections.Counter()
for c in st.values(): tot.update(c)
print('all',dict(tot))

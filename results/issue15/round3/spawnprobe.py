# Spawn probe (issue #15 round 3): for 60 buffer-B entries of one family group from the later half of
# a TPSP run, generate the scene (sim gen), roll it out with the constant-speed ego under z
# (sim rollout --perturb), and count objects that appear mid-episode within 25 m of the ego and
# collisions with such objects. usage: python3 spawnprobe.py SIM_BINARY car_following,cut_in,merge
# (reads /tmp/exp/probe_tpsp/buffer.jsonl: the probe run of the note).
import json,subprocess,math,sys
bin=sys.argv[1]; rows=[json.loads(l) for l in open('/tmp/exp/probe_tpsp/buffer.jsonl')]
rows=[r for r in rows[len(rows)//2:] if any(f in r['scene_id'] for f in sys.argv[2].split(','))][:60]
stats=dict(n=0,late_near=0,coll=0,coll_late=0)
for r in rows:
    _,fam,seed=r['scene_id'].split('/')
    json.dump(r['z'],open('z.json','w'))
    subprocess.run([bin,'gen','--family',fam,'--seed',seed,'--out','s.json'],check=True,capture_output=True)
    subprocess.run([bin,'rollout','s.json','--perturb','z.json','--log','roll.json','--policy','constant'],check=True,capture_output=True)
    d=json.load(open('roll.json')); stats['n']+=1
    prev=None; late={}
    for st in d['steps']:
        ids={o['obj']:o for o in st['objects']}
        e=st['ego']
        if prev is not None:
            for j,o in ids.items():
                if j not in prev:
                    dist=math.hypot(o['x']-e['x'],o['y']-e['y'])
                    late[j]=(st['k'],dist)
                    if dist<25: stats['late_near']+=1
        prev=ids
    m=d['metrics']
    if m['collided']:
        stats['coll']+=1
        # which object? last step objects nearest
        last=d['steps'][-1]; e=last['ego']
        j=min(last['objects'],key=lambda o:math.hypot(o['x']-e['x'],o['y']-e['y']))['obj']
        if j in late: stats["coll_late"]+=1; stats["late_fault"]=stats.get("late_fault",0)+m["at_fault"]
print(stats)

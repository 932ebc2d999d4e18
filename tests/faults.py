#!/usr/bin/env python3
"""Fault injection on the real binaries (issue #13): a short full-TPSP `coordinator up`, and in it,
one after another,

  1. kill -9 of the learner            (the supervisor restarts it; it goes on from its checkpoint)
  2. kill -9 of the perturber          (restarted; G_phi from its checkpoint, perturber.csv numbering on)
  3. kill -9 of an actor               (restarted)
  4. SIGSTOP of an actor past its lease, then SIGCONT (it must join again)
  5. corrupted chunks written through iceoryx2 to the running learner (`actor inject-chunk`: a NaN
     reward, an action out of range, a wrong magic, random bytes): each refused and counted in
     metrics.csv's dropped_bad, and the run goes on
  6. kill -9 of the coordinator, then `coordinator up --resume` (no orphans may hold a port)

and prints, for each, the versions lost (the latest version before the fault minus the learner's
last checkpoint, which a restarted learner goes on from), B entries lost, rows repeated in metrics.csv (a version twice, or env steps going
back), and the seconds until the run published a newer version (or, for 4, until the actor joined
again). A command, not a CI test: it trains for a few minutes.

  python3 tests/faults.py [--bin target/release] [--steps 6000000] [--port 50391] [--keep]

Only the standard library: it reads `coordinator stats --json`, metrics.csv and buffer.jsonl.
"""
import argparse, csv, json, os, signal, subprocess, sys, tempfile, time


def stats(bin_dir, addr):
    out = subprocess.run([f"{bin_dir}/coordinator", "stats", "--addr", f"http://{addr}", "--json"],
                         capture_output=True, text=True, timeout=20)
    return json.loads(out.stdout) if out.returncode == 0 else None


def wait_for(pred, timeout, every=0.25):
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = pred()
        if v:
            return time.time() - t0, v
        time.sleep(every)
    return None, None


def children(ppid):
    """Pids and command lines of the processes whose parent is ppid."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            if int(fields[1]) == ppid:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    out[int(d)] = f.read().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            pass
    return out


def alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def metrics_rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return list(csv.DictReader(f))


def repeated_rows(run_dir):
    rows = metrics_rows(run_dir)
    seen, rep, back, last_steps = set(), 0, 0, -1
    for r in rows:
        v, s = int(r["version"]), int(r["env_steps"])
        rep += v in seen
        back += s < last_steps
        seen.add(v)
        last_steps = max(last_steps, s)
    return rep + back, len(rows)


def latest_checkpoint(run_dir):
    try:
        with open(os.path.join(run_dir, "checkpoints", "latest")) as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return 0


def buffer_lines(run_dir):
    try:
        with open(os.path.join(run_dir, "buffer.jsonl")) as f:
            return sum(1 for l in f if l.strip())
    except OSError:
        return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default="target/release")
    ap.add_argument("--steps", type=int, default=6_000_000)
    ap.add_argument("--port", type=int, default=50391)
    ap.add_argument("--keep", action="store_true", help="keep the run directory")
    a = ap.parse_args()
    bin_dir = os.path.abspath(a.bin)
    run_dir = tempfile.mkdtemp(prefix="tpsp-faults-")
    os.rmdir(run_dir)
    addr = f"127.0.0.1:{a.port}"
    base = [f"{bin_dir}/coordinator", "up", "--addr", addr, "--no-eval", "--set", "perturber.addr=127.0.0.1:0",
            "--set", "coordinator.http_addr=", "--set", "coordinator.lease_ms=3000"]
    log = open(run_dir + ".log", "w")

    def start(extra):
        p = subprocess.Popen(base + extra, stdout=log, stderr=subprocess.STDOUT)
        ok, _ = wait_for(lambda: (s := stats(bin_dir, addr)) and s["policy_version"] >= 2 and s, 120)
        if ok is None:
            sys.exit(f"the run did not come up; see {run_dir}.log")
        return p

    coord = start(["--env-steps", str(a.steps), "--run-dir", run_dir])
    print(f"run {run_dir} (log {run_dir}.log), coordinator pid {coord.pid}", flush=True)
    table = []

    def role_pid(role):
        for pid, cmd in children(coord.pid).items():
            if cmd.split() and alive(pid) and os.path.basename(cmd.split()[0]) == role and (role != "actor" or "actor-0" in cmd):
                return pid
        return None

    def kill_role(role, how="kill"):
        time.sleep(8)  # a few versions between faults
        s0 = stats(bin_dir, addr)
        pid = role_pid(role)
        if pid is None:
            table.append((f"kill -9 {role}", "-", "-", "-", "no such child"))
            return
        b0 = s0.get("buffer_size", 0)
        os.kill(pid, signal.SIGKILL)
        # What a restarted learner goes on from: its last checkpoint (then the coordinator's latest).
        lost = max(0, s0["policy_version"] - latest_checkpoint(run_dir))
        t, s1 = wait_for(lambda: (s := stats(bin_dir, addr)) and role_pid(role) not in (None, pid)
                         and s["policy_version"] > s0["policy_version"] + 1 and s, 120)
        rep, _ = repeated_rows(run_dir)
        table.append((f"kill -9 {role}", lost, max(0, b0 - (s1 or {}).get("buffer_size", b0)), rep,
                      "not recovered" if t is None else f"{t:.1f}"))

    kill_role("learner")
    kill_role("perturber")
    kill_role("actor")

    # 4. SIGSTOP an actor past its lease (3 s here), then SIGCONT: it must join again.
    time.sleep(5)
    pid = role_pid("actor")
    log_path = os.path.join(run_dir, "logs", "actor-0.log")
    before = open(log_path).read().count("joined again")
    os.kill(pid, signal.SIGSTOP)
    time.sleep(6)
    os.kill(pid, signal.SIGCONT)
    t, _ = wait_for(lambda: open(log_path).read().count("joined again") > before, 30)
    rep, _ = repeated_rows(run_dir)
    table.append(("SIGSTOP actor 6 s (lease 3 s), SIGCONT", 0, 0, rep, "did not join again" if t is None else f"{t:.1f}"))

    # 5. Corrupted chunks through iceoryx2: refused, counted, and the run goes on.
    time.sleep(5)
    s0 = stats(bin_dir, addr)
    b0 = s0.get("buffer_size", 0)
    bad = lambda: sum(int(r.get("dropped_bad") or 0) for r in metrics_rows(run_dir))
    bad0, kinds = bad(), ["nan", "actions", "magic", "garbage"]
    t0 = time.time()
    for i, kind in enumerate(kinds):
        out = subprocess.run([f"{bin_dir}/actor", "inject-chunk", "--run-id", s0["run_id"], "--config",
                              os.path.join(run_dir, "config.toml"), "--kind", kind, "--actor-id", str(4000 + i)],
                             capture_output=True, text=True, timeout=60)
        if out.returncode != 0:
            print(f"inject-chunk --kind {kind} failed: {out.stderr.strip()}", flush=True)
    t, s1 = wait_for(lambda: bad() >= bad0 + len(kinds) and (s := stats(bin_dir, addr))
                     and s["policy_version"] > s0["policy_version"] + 1 and s, 90)
    rep, _ = repeated_rows(run_dir)
    table.append((f"{len(kinds)} corrupted chunks over iceoryx2", 0, max(0, b0 - (s1 or {}).get("buffer_size", b0)), rep,
                  f"not refused and counted (dropped_bad +{bad() - bad0})" if t is None
                  else f"{time.time() - t0:.1f} (dropped_bad +{bad() - bad0}, the run went on)"))

    # 6. kill -9 of the coordinator: its children must go; then --resume.
    time.sleep(8)
    s0 = stats(bin_dir, addr)
    kids = children(coord.pid)
    b0 = buffer_lines(run_dir)
    coord.send_signal(signal.SIGKILL)
    coord.wait()
    t_gone, _ = wait_for(lambda: not any(alive(k) for k in kids), 40)
    lost = max(0, s0["policy_version"] - latest_checkpoint(run_dir))
    orphans = [kids[k].split()[0] for k in kids if alive(k)]
    for k in kids:
        if alive(k):
            os.kill(k, signal.SIGKILL)
    time.sleep(1)
    t0 = time.time()
    coord = subprocess.Popen(base + ["--resume", run_dir], stdout=log, stderr=subprocess.STDOUT)
    t, s1 = wait_for(lambda: (s := stats(bin_dir, addr)) and s["policy_version"] > s0["policy_version"] and s, 120)
    rep, nrows = repeated_rows(run_dir)
    b1 = (s1 or {}).get("buffer_size", 0)
    note = f"{time.time() - t0:.1f}" if t is not None else "not recovered"
    table.append(("kill -9 coordinator, then --resume", lost, max(0, min(b0, 10_000) - b1), rep,
                  note + (f" (children gone in {t_gone:.1f} s)" if t_gone is not None else f" (orphans: {orphans})")))
    code = coord.wait(timeout=1800)
    rep, nrows = repeated_rows(run_dir)
    rows = metrics_rows(run_dir)
    print()
    print(f"{'fault':<42} {'versions lost':>13} {'B lost':>7} {'rows repeated':>13}  seconds to recover")
    for f, v, b, r, s in table:
        print(f"{f:<42} {str(v):>13} {str(b):>7} {str(r):>13}  {s}")
    print(f"\nthe resumed run exited {code}: {nrows} rows in metrics.csv, last version {rows[-1]['version']}, "
          f"env steps {rows[-1]['env_steps']} of {a.steps}; rows repeated or rewound over the whole run: {rep}")
    if not a.keep:
        subprocess.run(["rm", "-rf", run_dir])


if __name__ == "__main__":
    main()

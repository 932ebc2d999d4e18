//! `coordinator up` (full TPSP) on the real binaries, with a small budget: versions advance, chunks carry
//! advancing policy versions, `metrics.csv`, the TensorBoard events (checked with TensorBoard's
//! reader, in a venv the test makes), a Prometheus scrape (checked with the Prometheus project's
//! parser) and the eval JSON are written, and an actor killed with
//! SIGKILL mid-run is restarted while the run completes; so are the perturber and the learner (which
//! goes on from the coordinator's latest version, not from its older checkpoint).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tpsp_tests::{bin_dir, temp_dir};

#[test]
fn up_trains_publishes_and_survives_a_killed_actor() {
    let bins = bin_dir();
    let run_dir = temp_dir("up").join("run");
    let mut child = Command::new(bins.join("coordinator"))
        .args(["up", "--addr", "127.0.0.1:0", "--env-steps", "60000", "--run-dir"])
        .arg(&run_dir)
        .args([
            "--set",
            "run.name=it",
            "--set",
            "run.scenes=gen:*@0..40",
            "--set",
            "run.eval_scenes=gen:*@5000..5008",
            "--set",
            "run.eval_episodes=8",
            "--set",
            "run.select_episodes=8",
            "--set",
            "actor.num_envs=16",
            "--set",
            "actor.chunk_steps=32",
            "--set",
            "actor.scene_prefetch=16",
            "--set",
            "learner.batch_size=1024",
            "--set",
            "learner.minibatch_size=512",
            "--set",
            // No milestone checkpoint but v1: the learner killed below restarts from the newest
            // (transient) checkpoint, the version it last published.
            "learner.checkpoint_every=1000",
            "--set",
            "coordinator.restart_window_s=600",
            "--set",
            "perturber.addr=127.0.0.1:0",
            "--set",
            "perturber.update_interval=1",
            "--set",
            "perturber.update_batch=16",
            // The schedule gate off: with it, no scene is perturbed until the policy reaches 85%
            // of its goals, which a 60k-step run never does, and G_φ would not train.
            "--set",
            "buffer.gate_goal_rate=0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("coordinator starts");
    // Collect stderr lines on a thread.
    let (tx, rx) = mpsc::channel::<String>();
    let stderr = child.stderr.take().expect("piped stderr");
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            for part in line.split('\r') {
                let _ = tx.send(part.to_string());
            }
        }
    });
    let stdout = child.stdout.take().expect("piped stdout");
    let out_thread = std::thread::spawn(move || std::io::read_to_string(stdout).unwrap_or_default());

    let deadline = Instant::now() + Duration::from_secs(600);
    let mut log = Vec::new();
    let mut actor_pid: Option<u32> = None;
    let mut perturber_pid: Option<u32> = None;
    let mut learner_pid: Option<u32> = None;
    let mut killed = false;
    let mut perturber_killed = false;
    let mut learner_killed = false;
    let mut scrape: Option<String> = None;
    let mut page_check: Option<std::thread::JoinHandle<Result<String, String>>> = None;
    loop {
        while let Ok(l) = rx.try_recv() {
            if let Some(rest) = l.strip_prefix("coordinator: started actor-0 (pid ") {
                actor_pid = rest.trim_end_matches(')').parse().ok();
            }
            if let Some(rest) = l.strip_prefix("coordinator: started perturber-0 (pid ") {
                perturber_pid = rest.trim_end_matches(')').parse().ok();
            }
            if let Some(rest) = l.strip_prefix("coordinator: started learner-0 (pid ") {
                learner_pid = rest.trim_end_matches(')').parse().ok();
            }
            log.push(l);
        }
        let rows = std::fs::read_to_string(run_dir.join("metrics.csv"))
            .map(|s| s.lines().count().saturating_sub(1))
            .unwrap_or(0);
        if !killed && rows >= 2 {
            let pid = actor_pid.expect("the coordinator names actor-0's pid");
            let st = Command::new("kill").args(["-9", &pid.to_string()]).status().expect("kill runs");
            assert!(st.success(), "kill -9 {pid}");
            killed = true;
        }
        if page_check.is_none() && rows >= 3 {
            // The status page mid-run, on its own thread (Chromium takes seconds to start).
            let addr = std::fs::read_to_string(run_dir.join("http_addr")).expect("RUN_DIR/http_addr");
            let dir = run_dir.clone();
            page_check = Some(std::thread::spawn(move || status_page_check(addr.trim(), &dir)));
        }
        if !perturber_killed && rows >= 4 {
            let pid = perturber_pid.expect("the coordinator names perturber-0's pid");
            let st = Command::new("kill").args(["-9", &pid.to_string()]).status().expect("kill runs");
            assert!(st.success(), "kill -9 {pid}");
            perturber_killed = true;
        }
        if !learner_killed && rows >= 6 {
            let pid = learner_pid.expect("the coordinator names learner-0's pid");
            let st = Command::new("kill").args(["-9", &pid.to_string()]).status().expect("kill runs");
            assert!(st.success(), "kill -9 {pid}");
            learner_killed = true;
        }
        if scrape.is_none() && learner_killed && rows >= 9 {
            // Prometheus /metrics, at the address the coordinator wrote (a free port).
            let addr = std::fs::read_to_string(run_dir.join("http_addr")).expect("RUN_DIR/http_addr");
            scrape = Some(http_get(addr.trim(), "/metrics"));
        }
        if let Ok(Some(status)) = child.try_wait() {
            while let Ok(l) = rx.recv_timeout(Duration::from_millis(200)) {
                log.push(l);
            }
            let text = log.join("\n");
            assert!(status.success(), "coordinator failed ({status}):\n{text}");
            break;
        }
        assert!(Instant::now() < deadline, "the run did not finish in time:\n{}", log.join("\n"));
        std::thread::sleep(Duration::from_millis(200));
    }
    let text = log.join("\n");
    let stdout = out_thread.join().unwrap_or_default();
    let page = page_check.expect("the run ended before the status page was checked").join().expect("page check thread");
    match page {
        Ok(note) => eprintln!("{note}"),
        Err(e) => panic!("status page: {e}"),
    }
    assert!(killed, "the run ended before an actor could be killed:\n{text}");
    assert!(text.contains("coordinator: actor-0 exited"), "the kill was not noticed:\n{text}");
    assert!(text.contains("coordinator: restarted actor-0"), "actor-0 was not restarted:\n{text}");
    assert!(text.contains("coordinator: finished"), "{text}");
    assert!(perturber_killed, "the run ended before the perturber could be killed:\n{text}");
    assert!(text.contains("coordinator: restarted perturber-0"), "the perturber was not restarted:\n{text}");
    assert!(learner_killed, "the run ended before the learner could be killed:\n{text}");
    assert!(text.contains("coordinator: restarted learner-0"), "the learner was not restarted:\n{text}");

    // TPSP is on by default: G_φ trained on paired reports, and B received candidates.
    let batches = std::fs::read_to_string(run_dir.join("perturber.csv")).expect("perturber.csv");
    let updates = batches.lines().skip(1).filter(|l| !l.trim().is_empty()).count();
    assert!(updates >= 3, "G_φ updates in perturber.csv:\n{batches}");
    let buffer = std::fs::read_to_string(run_dir.join("buffer.jsonl")).unwrap_or_default();
    assert!(buffer.lines().count() >= 1, "buffer.jsonl has no entries");

    // At least 3 published versions, one metrics row each, versions increasing.
    let metrics = std::fs::read_to_string(run_dir.join("metrics.csv")).expect("metrics.csv");
    let versions: Vec<u64> = metrics.lines().skip(1).filter_map(|l| l.split(',').next()?.parse().ok()).collect();
    assert!(versions.len() >= 3, "metrics.csv:\n{metrics}");
    // Consecutive: the killed learner lost no version, and none was published twice.
    assert!(versions.windows(2).all(|w| w[1] == w[0] + 1), "versions must go up by one:\n{metrics}");

    // The learner saw chunks collected under advancing policy versions, and its restart went on
    // from its newest checkpoint (or the coordinator's latest version, where that was newer).
    let learner_log = std::fs::read_to_string(run_dir.join("logs/learner-0.log")).expect("learner log");
    assert!(learner_log.contains("resuming from checkpoint"), "the restarted learner did not resume from a checkpoint");
    let ckpts: Vec<String> = std::fs::read_dir(run_dir.join("checkpoints"))
        .expect("checkpoints")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with("policy-v"))
        .collect();
    assert!(ckpts.len() <= 3, "only v1, the newest and the selected-from milestones (none here) stay: {ckpts:?}");
    let chunk_versions: Vec<u64> = learner_log
        .lines()
        .filter_map(|l| l.split("chunk_version_max=").nth(1)?.split_whitespace().next()?.parse().ok())
        .collect();
    assert!(
        chunk_versions.len() >= 3 && chunk_versions.iter().max() > chunk_versions.iter().min(),
        "chunk versions: {chunk_versions:?}"
    );

    // The evaluation of the initial and the final policy.
    for label in ["initial", "final", "initial-sampled", "final-sampled"] {
        let p = run_dir.join("eval").join(format!("{label}.json"));
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
                .expect("eval JSON");
        assert_eq!(j["episodes"], 8, "{j}");
        let sampled = label.ends_with("-sampled");
        assert_eq!(j["actions"].as_str().unwrap_or("").starts_with("sampled"), sampled, "{label}: {}", j["actions"]);
        for k in ["nc", "dac", "ttc", "ep", "goal", "collision", "off_road"] {
            let v = j[k].as_f64().unwrap_or(-1.0);
            assert!((0.0..=100.0).contains(&v), "{k} = {v}");
        }
    }
    assert!(stdout.contains("evaluation of policy"), "{stdout}");
    // The IDM reference driver on the same held-out episodes, a row of the summary.
    let idm: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("eval/reference-idm.json")).expect("eval/reference-idm.json"),
    )
    .expect("reference JSON");
    assert_eq!((idm["driver"].as_str(), idm["episodes"].as_u64()), (Some("idm"), Some(8)), "{idm}");
    assert!(stdout.contains("IDM reference driver"), "{stdout}");
    // Checkpoint selection on the validation scenes: the selected version is one of the
    // validated candidates, the latest among them, and it was evaluated like the final one.
    let sel: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("eval/select.json")).expect("eval/select.json"))
            .expect("select JSON");
    let versions: Vec<u64> =
        sel["candidates"].as_array().expect("candidates").iter().filter_map(|c| c["version"].as_u64()).collect();
    let latest: u64 = std::fs::read_to_string(run_dir.join("checkpoints/latest")).unwrap().trim().parse().unwrap();
    assert!(versions.contains(&latest) && versions.contains(&sel["selected"].as_u64().unwrap_or(0)), "{sel}");
    let selected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("eval/selected.json")).expect("eval/selected.json"))
            .expect("selected JSON");
    assert_eq!(selected["policy_version"], sel["selected"], "{selected}");
    assert!(stdout.contains("Summary of the held-out evaluations"), "{stdout}");
    assert!(run_dir.join("plots/return.png").exists() || run_dir.join("plots/sps.png").exists());

    // Prometheus: the scrape parses with the Prometheus project's parser and holds the run.
    let scrape = scrape.expect("the run ended before /metrics was scraped");
    assert!(scrape.starts_with("HTTP/1.1 200"), "{scrape}");
    let body = scrape.split_once("\r\n\r\n").map(|(_, b)| b).unwrap_or("");
    let prom = run_dir.join("metrics.prom");
    std::fs::write(&prom, body).expect("writing the scrape");
    let venv = tpsp_tests::python_venv("check", &["tensorboard", "prometheus-client"]);
    python_check(venv.as_deref(), "prom_check", &prom);

    // TensorBoard: the events in tb/ hold what the CSVs hold, read by TensorBoard's own reader.
    assert!(
        std::fs::read_dir(run_dir.join("tb")).is_ok_and(|d| d.count() >= 2),
        "tb/ holds the coordinator's and the perturber's event files"
    );
    python_check(venv.as_deref(), "tb_check", &run_dir);
}

/// Run `tests/<name>.py ARG` in the check venv and require its "<name>: OK" line; skip with a
/// message without the venv.
fn python_check(venv: Option<&std::path::Path>, name: &str, arg: &std::path::Path) {
    let Some(venv) = venv else {
        eprintln!("SKIP {name} (no Python venv with tensorboard and prometheus-client)");
        return;
    };
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("{name}.py"));
    let out = Command::new(venv.join("bin/python")).arg(&script).arg(arg).output().expect("python runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.contains(&format!("{name}: OK")), "{text}");
    eprintln!("{}", text.trim());
}

/// The status page mid-run: `/api/status` holds the run (its workers, a version, curves), `/`
/// is the page, `/scene/0.png` a PNG once B holds an entry; then, where Chromium is installed,
/// the page as a browser runs it: its DOM after the script ran (worker rows, the version, the
/// canvases) and a screenshot, `RUN_DIR/status.png`.
fn status_page_check(addr: &str, run_dir: &std::path::Path) -> Result<String, String> {
    let body = |r: &str| r.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    let api = http_get(addr, "/api/status");
    if !api.starts_with("HTTP/1.1 200") {
        return Err(format!("/api/status: {api}"));
    }
    let s: serde_json::Value =
        serde_json::from_str(&body(&api)).map_err(|e| format!("/api/status JSON: {e}: {api}"))?;
    let workers = s["workers"].as_array().map_or(0, |w| w.len());
    // Four workers, though one may be between a kill and its restart's Join.
    if workers < 3 || s["version"].as_u64().unwrap_or(0) == 0 || s["history"].as_array().is_none_or(|h| h.is_empty()) {
        return Err(format!("/api/status lacks the run: {s}"));
    }
    let roles: Vec<&str> = s["workers"].as_array().into_iter().flatten().filter_map(|w| w["role"].as_str()).collect();
    for r in ["learner", "actor"] {
        if !roles.contains(&r) {
            return Err(format!("no {r} among the workers: {s}"));
        }
    }
    let page = http_get(addr, "/");
    if !(page.starts_with("HTTP/1.1 200") && page.contains("id=\"workers\"") && page.contains("/api/status")) {
        return Err(format!("/ is not the status page: {}", &page[..page.len().min(400)]));
    }
    if s["buffer"]["top"].as_array().is_some_and(|t| !t.is_empty()) {
        let png = http_get_bytes(addr, "/scene/0.png");
        let at = png.windows(4).position(|w| w == b"\r\n\r\n").map_or(0, |i| i + 4);
        if !(png.starts_with(b"HTTP/1.1 200") && png[at..].starts_with(b"\x89PNG")) {
            return Err(format!("/scene/0.png: {}", String::from_utf8_lossy(&png[..png.len().min(300)])));
        }
    }
    let bad = http_get(addr, "/scene/x.png");
    if !bad.starts_with("HTTP/1.1 404") {
        return Err(format!("/scene/x.png should be 404: {bad}"));
    }
    let Some(chrome) = tpsp_tests::chromium() else {
        return Ok("status page: API and page checked; SKIP the browser check (no Chromium)".into());
    };
    let url = format!("http://{addr}/");
    let headless = |extra: &[&str]| {
        Command::new(&chrome)
            .args(["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--virtual-time-budget=4000"])
            .args(extra)
            .arg(&url)
            .output()
            .map_err(|e| format!("starting {}: {e}", chrome.display()))
    };
    let dom = headless(&["--dump-dom"])?;
    let dom = String::from_utf8_lossy(&dom.stdout).into_owned();
    let rows = dom.matches("<tr class=\"worker\">").count();
    let version_shown = dom.split("id=\"version\">").nth(1).is_some_and(|t| t.starts_with('v'));
    if rows < 3 || !version_shown || !dom.contains("id=\"curve-goal\"") || !dom.contains("data-updated=") {
        return Err(format!("the page as Chromium ran it lacks the run ({rows} worker rows): {dom}"));
    }
    let shot = run_dir.join("status.png");
    let arg = format!("--screenshot={}", shot.display());
    headless(&[&arg, "--window-size=1280,1400"])?;
    let png = std::fs::read(&shot).map_err(|e| format!("no screenshot at {}: {e}", shot.display()))?;
    if !png.starts_with(b"\x89PNG") || png.len() < 20_000 {
        return Err(format!("the screenshot {} is not a drawn page ({} bytes)", shot.display(), png.len()));
    }
    Ok(format!(
        "status page: API, page, DOM in Chromium ({rows} worker rows) and screenshot {} checked",
        shot.display()
    ))
}

/// A plain HTTP/1.1 GET as bytes (the whole response, headers included).
fn http_get_bytes(addr: &str, path: &str) -> Vec<u8> {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(addr).unwrap_or_else(|e| panic!("connecting to {addr}: {e}"));
    c.set_read_timeout(Some(Duration::from_secs(10))).expect("timeout");
    write!(c, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").expect("request");
    let mut out = Vec::new();
    c.read_to_end(&mut out).expect("response");
    out
}

/// A plain HTTP/1.1 GET (the whole response, headers included).
fn http_get(addr: &str, path: &str) -> String {
    String::from_utf8_lossy(&http_get_bytes(addr, path)).into_owned()
}

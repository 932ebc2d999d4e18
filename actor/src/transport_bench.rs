//! `actor bench-transport`: chunk throughput from an actor to a learner over iceoryx2 shared
//! memory and over the trajectory relay (`tpsp.v1.TrajectoryRelay` on loopback), in one run,
//! with the same chunks and the same receiving work, so that the two compare as a ratio.
//!
//! Each repeat sends `chunks` chunks of the run's layout (E envs × T steps × D floats) from a
//! sending thread to a receiving thread that checks every chunk with `ChunkView::parse`, as the
//! learner does; the relay's receiving side is the learner's own (its handler checks a chunk and
//! queues it `RELAY_QUEUE` deep for the learner's loop, which reads its shape again). Time runs from the
//! first chunk checked to the last, scaled by n / (n − 1). The sender copies a valid chunk into
//! each buffer (every byte written once, as the sim loop writes a chunk); the sim's own cost is
//! not part of the transport's.

use anyhow::{Context, Result};
use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::{Duration, Instant};
use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkView, ChunkWriter, Expectation};
use tpsp_proto::relay::{RelaySender, RelayService};
use tpsp_proto::shm::{ChunkPublisher, ChunkSubscriber};

/// Bench settings.
#[derive(Clone, Copy, Debug)]
pub struct Settings {
    pub layout: ChunkLayout,
    /// Chunks per repeat and transport.
    pub chunks: u64,
    pub repeats: usize,
}

/// One transport's figures: seconds per repeat.
#[derive(Clone, Debug, Default)]
pub struct Figures {
    pub seconds: Vec<f64>,
    /// Relay only: chunks the decoder left unaligned, which the handler copied.
    pub realigned: u64,
}

impl Figures {
    /// Median GB/s (10⁹ bytes) of chunk bytes.
    pub fn gb_per_s(&self, s: &Settings) -> f64 {
        s.chunks as f64 * s.layout.total_bytes() as f64 / tpsp_sim::bench::median(&self.seconds) / 1e9
    }

    /// Median env steps per second the chunks carry (E × T per chunk).
    pub fn env_steps_per_s(&self, s: &Settings) -> f64 {
        let per_chunk = (s.layout.num_envs() * s.layout.num_steps()) as f64;
        s.chunks as f64 * per_chunk / tpsp_sim::bench::median(&self.seconds)
    }
}

fn chunk(layout: ChunkLayout, run_id_hash: u64, seq_no: u64) -> Result<AlignedBuf> {
    let mut buf = AlignedBuf::zeroed(layout.total_bytes());
    let meta = ChunkMeta { run_id_hash, actor_id: 1, policy_version: 1, seq_no };
    ChunkWriter::new(buf.as_bytes_mut(), layout, &meta)?.finish();
    Ok(buf)
}

/// One repeat over shared memory: a publisher thread and this thread as the subscriber.
fn shm_once(s: &Settings, run_id: &str) -> Result<f64> {
    let expect =
        Expectation { run_id_hash: tpsp_proto::chunk::run_id_hash(run_id), obs_dim: s.layout.obs_dim() as u32 };
    let mut sub = ChunkSubscriber::open(run_id)?;
    let template = chunk(s.layout, expect.run_id_hash, 0)?;
    let (layout, n, rid) = (s.layout, s.chunks, run_id.to_string());
    let sender = std::thread::spawn(move || -> Result<()> {
        let mut p = ChunkPublisher::open(&rid, 1, layout.total_bytes())?;
        p.wait_ready(Duration::from_secs(10))?;
        for _ in 0..n {
            // Every byte written once, as the actor's sim loop writes a chunk.
            let mut loan = p.loan(layout.total_bytes())?;
            loan.bytes_mut().copy_from_slice(template.as_bytes());
            p.publish(loan)?;
        }
        // Keep the samples alive until they are read.
        std::thread::sleep(Duration::from_millis(500));
        Ok(())
    });
    let mut got = 0u64;
    let mut t0 = None;
    let deadline = Instant::now() + Duration::from_secs(120);
    while got < s.chunks {
        anyhow::ensure!(Instant::now() < deadline, "shm: {got} of {} chunks within 120 s", s.chunks);
        let ok = sub.recv_timeout(Duration::from_millis(200), |b| ChunkView::parse(b, &expect).map(|_| ()))?;
        if let Some(r) = ok {
            r.context("shm: a chunk failed the gate")?;
            t0.get_or_insert_with(Instant::now);
            got += 1;
        }
    }
    let secs = t0.map_or(0.0, |t| t.elapsed().as_secs_f64());
    sender.join().map_err(|_| anyhow::anyhow!("the shm sender panicked"))??;
    // The first chunk's arrival starts the clock: count one chunk fewer.
    Ok(secs * s.chunks as f64 / (s.chunks - 1).max(1) as f64)
}

/// One repeat over the relay: a learner-side server (one runtime thread, as the learner has)
/// and an actor-side sender (one runtime thread, as the actor has) on loopback.
fn relay_once(s: &Settings, run_id_hash: u64) -> Result<(f64, u64)> {
    let expect = Expectation { run_id_hash, obs_dim: s.layout.obs_dim() as u32 };
    let server_rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let (svc, mut rx) = RelayService::new(expect, None);
    let stats = svc.stats();
    let listener = server_rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let addr = listener.local_addr()?;
    let server = svc.into_server(&s.layout);
    let layout = s.layout;
    server_rt.spawn(async move {
        let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
        let _ = tpsp_proto::relay::server_builder(&layout).add_service(server).serve_with_incoming(incoming).await;
    });
    let client_rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let (_addr_tx, addr_rx) = tokio::sync::watch::channel(format!("http://{addr}"));
    let sender = RelaySender::start(
        client_rt.handle(),
        addr_rx,
        Arc::new(AtomicU64::new(1)),
        None,
        tpsp_proto::relay::max_message(&s.layout),
    );
    let template = chunk(s.layout, run_id_hash, 0)?;
    let n = s.chunks;
    let send = std::thread::spawn(move || -> Result<()> {
        for _ in 0..n {
            // A fresh buffer per chunk, as the actor's relay sink loans one, every byte
            // written once.
            sender.send_blocking(AlignedBuf::from_bytes(template.as_bytes()).into(), || false)?;
        }
        Ok(())
    });
    let mut got = 0u64;
    let mut t0 = None;
    while got < s.chunks {
        let c = server_rt
            .block_on(async { tokio::time::timeout(Duration::from_secs(120), rx.recv()).await })
            .ok()
            .flatten()
            .with_context(|| format!("relay: {got} of {} chunks within 120 s", s.chunks))?;
        // What the learner's loop does with a relayed chunk (the handler checked its values).
        anyhow::ensure!(c.view().num_envs() == s.layout.num_envs(), "relay: a chunk of another shape");
        t0.get_or_insert_with(Instant::now);
        got += 1;
    }
    let secs = t0.map_or(0.0, |t| t.elapsed().as_secs_f64());
    send.join().map_err(|_| anyhow::anyhow!("the relay sender panicked"))??;
    let realigned = stats.realigned.load(std::sync::atomic::Ordering::Relaxed);
    Ok((secs * s.chunks as f64 / (s.chunks - 1).max(1) as f64, realigned))
}

/// Both transports, `repeats` times each, alternating (shm, relay, shm, …) so that a machine
/// that slows down mid-run slows both.
pub fn run(s: &Settings, mut progress: impl FnMut(&str, usize, f64)) -> Result<(Figures, Figures)> {
    anyhow::ensure!(s.chunks >= 2 && s.repeats >= 1, "--chunks must be ≥ 2 and --repeats ≥ 1");
    let (mut shm, mut relay) = (Figures::default(), Figures::default());
    for r in 0..s.repeats {
        let run_id = format!("bench-transport-{}-{r}", std::process::id());
        let t = shm_once(s, &run_id)?;
        progress("shm", r, t);
        shm.seconds.push(t);
        let (t, realigned) = relay_once(s, tpsp_proto::chunk::run_id_hash(&run_id))?;
        progress("relay", r, t);
        relay.seconds.push(t);
        relay.realigned += realigned;
    }
    Ok((shm, relay))
}

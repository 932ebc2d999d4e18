//! Trajectory transport benchmark (ARCHITECTURE §10: chunks at ≥ 50% of memcpy bandwidth).
//!
//! `cargo run --release -p tpsp-proto --example transport_bench [-- --repeats 5 --rounds 6]`
//!
//! A single_host chunk (E = 64, T = 64, D = 998, about 16.7 MB) goes from a publisher *process* (this executable,
//! re-spawned with `--publish`) to a subscriber in this process over iceoryx2; the subscriber validates every
//! chunk with `ChunkView::parse` (which reads every value) and checks `seq_no`. Two publisher modes:
//! - `in-place`: the actor's path: `loan` (a zero-filled sample), then `ChunkWriter` rows copied from a source
//!   chunk;
//! - `copy`: `publish_copy`, one copy into an uninitialised sample (the path for chunks already in memory).
//!
//! Throughput is measured at the subscriber over rounds of chunks after a warm-up (median over rounds), against a
//! plain single-thread memcpy of the same bytes (median of 12 after a warm-up), both taken in each of several repeats that
//! interleave baseline and modes, so that each ratio compares figures taken close in time (this machine's memory
//! bandwidth varies a lot from second to second). Printed: medians over repeats [min, max]. Per-chunk time splits
//! are printed for both sides (publisher: loan / write / send, where send includes blocking on a full buffer;
//! subscriber: waiting for data / parse).

use std::error::Error;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tpsp_proto::chunk::{AlignedBuf, ChunkLayout, ChunkMeta, ChunkView, ChunkWriter, Expectation};
use tpsp_proto::shm::{ChunkPublisher, ChunkSubscriber};

const RUN_HASH: u64 = 0x7e57;
const SHAPE: (usize, usize, usize) = (64, 64, 998);
const EXPECT: Expectation = Expectation { run_id_hash: RUN_HASH, obs_dim: SHAPE.2 as u32 };
/// Chunks received before timing starts (at least ~250 ms: this machine needs about 100–200 ms of sustained work
/// before its copy bandwidth ramps from ~2.5 to ~13 GB/s).
const WARMUP_CHUNKS: usize = 64;
/// Untimed busy copying before the baseline is timed, for the same reason.
const WARMUP_TIME: Duration = Duration::from_millis(400);
const CHUNKS_PER_ROUND: usize = 16;

type Res<T> = Result<T, Box<dyn Error>>;

fn source_chunk(layout: ChunkLayout) -> Res<AlignedBuf> {
    let mut buf = AlignedBuf::zeroed(layout.total_bytes());
    let meta = ChunkMeta { run_id_hash: RUN_HASH, ..Default::default() };
    let mut writer = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta)?;
    for t in 0..=layout.num_steps() {
        for (idx, x) in writer.obs_row_mut(t).iter_mut().enumerate() {
            *x = ((t * 31 + idx) % 1000) as f32 * 0.01 - 5.0;
        }
        writer.value_row_mut(t).fill(0.5);
    }
    for t in 0..layout.num_steps() {
        for (env_idx, a) in writer.actions_row_mut(t).iter_mut().enumerate() {
            *a = ((t + env_idx) % 91) as u16;
        }
        writer.logp_row_mut(t).fill(-4.5);
        writer.reward_row_mut(t).fill(0.1);
    }
    writer.finish();
    Ok(buf)
}

/// (median, min, max).
fn stats(mut xs: Vec<f64>) -> (f64, f64, f64) {
    xs.sort_by(f64::total_cmp);
    (xs[xs.len() / 2], xs[0], xs[xs.len() - 1])
}

fn gbps(bytes: usize, elapsed: Duration) -> f64 {
    bytes as f64 / elapsed.as_secs_f64() / 1e9
}

/// Mean milliseconds per chunk.
fn ms_per(total: Duration, num_chunks: u64) -> f64 {
    total.as_secs_f64() * 1e3 / num_chunks as f64
}

/// The child: publishes `num_chunks` chunks in `mode`, then prints its time split to stdout.
fn publish(run_id: &str, num_chunks: u64, mode: &str) -> Res<()> {
    let layout = ChunkLayout::new(SHAPE.0, SHAPE.1, SHAPE.2)?;
    let mut src = source_chunk(layout)?;
    let mut publisher = ChunkPublisher::open(run_id, 1, layout.total_bytes())?;
    let (mut loan_time, mut write_time, mut send_time) = (Duration::ZERO, Duration::ZERO, Duration::ZERO);
    if mode == "copy" {
        for seq_no in 0..num_chunks {
            src.as_bytes_mut()[40..48].copy_from_slice(&seq_no.to_le_bytes());
            let start = Instant::now();
            publisher.publish_copy(src.as_bytes())?;
            send_time += start.elapsed();
        }
    } else {
        let view = ChunkView::parse(src.as_bytes(), &EXPECT)?;
        let num_envs = layout.num_envs();
        for seq_no in 0..num_chunks {
            let start = Instant::now();
            let mut loan = publisher.loan(layout.total_bytes())?;
            let loaned = Instant::now();
            let meta = ChunkMeta { run_id_hash: RUN_HASH, actor_id: 1, policy_version: 0, seq_no };
            let mut writer = ChunkWriter::new(loan.bytes_mut(), layout, &meta)?;
            for t in 0..=layout.num_steps() {
                writer.obs_row_mut(t).copy_from_slice(view.obs_row(t));
                writer.value_row_mut(t).copy_from_slice(&view.values()[t * num_envs..(t + 1) * num_envs]);
            }
            for t in 0..layout.num_steps() {
                let row = t * num_envs..(t + 1) * num_envs;
                writer.actions_row_mut(t).copy_from_slice(&view.actions()[row.clone()]);
                writer.logp_row_mut(t).copy_from_slice(&view.logp()[row.clone()]);
                writer.reward_row_mut(t).copy_from_slice(&view.rewards()[row.clone()]);
                writer.done_row_mut(t).copy_from_slice(&view.dones()[row.clone()]);
                writer.truncated_row_mut(t).copy_from_slice(&view.truncated()[row.clone()]);
                writer.trunc_value_row_mut(t).copy_from_slice(&view.trunc_values()[row]);
            }
            writer.finish();
            let written = Instant::now();
            publisher.publish(loan)?;
            loan_time += loaned - start;
            write_time += written - loaned;
            send_time += written.elapsed();
        }
    }
    // The parent reads this line: loan, write and send ms/chunk.
    println!("{} {} {}", ms_per(loan_time, num_chunks), ms_per(write_time, num_chunks), ms_per(send_time, num_chunks));
    // Stay until the subscriber has drained the last chunks.
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

/// One mode's figures from one repeat.
struct TransportRun {
    /// Median GB/s over rounds.
    gbps: f64,
    /// Publisher loan (zero-fill), write and send ms/chunk; subscriber wait and parse ms/chunk.
    split_ms: [f64; 5],
}

/// The parent's side of one mode.
fn transport(layout: ChunkLayout, mode: &str, rounds: usize, repeat: usize) -> Res<TransportRun> {
    let run_id = format!("bench-{}-{mode}-{repeat}", std::process::id());
    let mut subscriber = ChunkSubscriber::open(&run_id)?;
    let num_chunks = WARMUP_CHUNKS + rounds * CHUNKS_PER_ROUND;
    let child = Command::new(std::env::current_exe()?)
        .args(["--publish", &run_id, &num_chunks.to_string(), mode])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()?;
    let mut rates = Vec::with_capacity(rounds);
    let mut round_start = Instant::now();
    let (mut wait_time, mut parse_time) = (Duration::ZERO, Duration::ZERO);
    for seq_no in 0..num_chunks as u64 {
        let start = Instant::now();
        let chunk = subscriber.recv_chunk_timeout(Duration::from_secs(60))?.ok_or("no chunk within 60 s")?;
        let received = Instant::now();
        let view = ChunkView::parse(&chunk, &EXPECT)?;
        if view.header().seq_no != seq_no {
            return Err(format!("chunk {} arrived, expected {seq_no}", view.header().seq_no).into());
        }
        drop(chunk);
        let num_received = seq_no as usize + 1;
        if num_received > WARMUP_CHUNKS {
            wait_time += received - start;
            parse_time += received.elapsed();
        }
        if num_received == WARMUP_CHUNKS {
            round_start = Instant::now();
        } else if num_received > WARMUP_CHUNKS && (num_received - WARMUP_CHUNKS).is_multiple_of(CHUNKS_PER_ROUND) {
            rates.push(gbps(CHUNKS_PER_ROUND * layout.total_bytes(), round_start.elapsed()));
            round_start = Instant::now();
        }
    }
    let output = child.wait_with_output()?;
    if !output.status.success() {
        return Err(format!("publisher exited with {}", output.status).into());
    }
    let publisher_ms: Vec<f64> =
        String::from_utf8_lossy(&output.stdout).split_whitespace().map(str::parse).collect::<Result<_, _>>()?;
    let [loan_ms, write_ms, send_ms] = publisher_ms[..] else {
        return Err("publisher printed no time split".into());
    };
    let num_timed = (rounds * CHUNKS_PER_ROUND) as u64;
    Ok(TransportRun {
        gbps: stats(rates).0,
        split_ms: [loan_ms, write_ms, send_ms, ms_per(wait_time, num_timed), ms_per(parse_time, num_timed)],
    })
}

/// Median GB/s of `num` single-thread memcpys and parses of the chunk, after a warm-up.
fn in_process(src: &AlignedBuf, dst: &mut AlignedBuf, num: usize) -> Res<(f64, f64)> {
    let warmup_start = Instant::now();
    while warmup_start.elapsed() < WARMUP_TIME {
        dst.as_bytes_mut().copy_from_slice(std::hint::black_box(src.as_bytes()));
    }
    let (mut memcpy, mut parse) = (Vec::new(), Vec::new());
    for _ in 0..num {
        let start = Instant::now();
        dst.as_bytes_mut().copy_from_slice(std::hint::black_box(src.as_bytes()));
        memcpy.push(gbps(src.len(), start.elapsed()));
        let start = Instant::now();
        std::hint::black_box(ChunkView::parse(std::hint::black_box(dst.as_bytes()), &EXPECT)?);
        parse.push(gbps(src.len(), start.elapsed()));
    }
    Ok((stats(memcpy).0, stats(parse).0))
}

fn print_row(label: &str, xs: Vec<f64>, unit: &str) {
    let (median, min, max) = stats(xs);
    println!("{label:<34} {median:7.2} [{min:.2}, {max:.2}] {unit}");
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--publish") {
        let [_, _, run_id, num_chunks, mode] = args.as_slice() else {
            return Err("usage: --publish RUN_ID NUM_CHUNKS MODE".into());
        };
        return publish(run_id, num_chunks.parse()?, mode);
    }
    let mut repeats = 5;
    let mut rounds = 6;
    let mut rest = args[1..].iter();
    while let Some(flag) = rest.next() {
        let value: usize = rest.next().ok_or_else(|| format!("{flag} needs a value"))?.parse()?;
        match flag.as_str() {
            "--repeats" => repeats = value.max(1),
            "--rounds" => rounds = value.max(1),
            other => return Err(format!("unknown argument {other:?} (--repeats N, --rounds N)").into()),
        }
    }
    let layout = ChunkLayout::new(SHAPE.0, SHAPE.1, SHAPE.2)?;
    let bytes = layout.total_bytes();
    let src = source_chunk(layout)?;
    let mut dst = AlignedBuf::from_bytes(src.as_bytes()); // pages touched before timing
    let (mut memcpy, mut parse) = (Vec::new(), Vec::new());
    let modes = ["in-place", "copy"];
    let mut runs: Vec<Vec<TransportRun>> = modes.iter().map(|_| Vec::new()).collect();
    // Repeats interleave the baseline with both modes, so each ratio compares figures taken close in time.
    for repeat in 0..repeats {
        let (memcpy_gbps, parse_gbps) = in_process(&src, &mut dst, 12)?;
        memcpy.push(memcpy_gbps);
        parse.push(parse_gbps);
        for (mode, mode_runs) in modes.iter().zip(&mut runs) {
            mode_runs.push(transport(layout, mode, rounds, repeat)?);
        }
    }
    println!(
        "chunk E={} T={} D={}: {bytes} bytes ({:.1} MB); {repeats} repeats of [12 memcpys, {rounds} rounds of {} \
         chunks per mode]; medians over repeats [min, max]",
        SHAPE.0,
        SHAPE.1,
        SHAPE.2,
        bytes as f64 / 1e6,
        CHUNKS_PER_ROUND
    );
    print_row("memcpy, 1 thread", memcpy.clone(), "GB/s");
    print_row("ChunkView::parse only, 1 thread", parse, "GB/s");
    for (mode, mode_runs) in modes.iter().zip(&runs) {
        print_row(&format!("iceoryx2 {mode} + parse, 2 procs"), mode_runs.iter().map(|r| r.gbps).collect(), "GB/s");
        let ratios = mode_runs.iter().zip(&memcpy).map(|(r, m)| 100.0 * r.gbps / m).collect();
        print_row("  ratio to memcpy of its repeat", ratios, "%");
        let split = |idx: usize| stats(mode_runs.iter().map(|r| r.split_ms[idx]).collect()).0;
        println!(
            "  ms/chunk: publisher loan (zero-fill) {:.2}, write {:.2}, send {:.2}; subscriber wait {:.2}, parse {:.2}",
            split(0),
            split(1),
            split(2),
            split(3),
            split(4)
        );
    }
    Ok(())
}

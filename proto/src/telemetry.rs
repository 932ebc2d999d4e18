//! Logging set-up shared by the binaries, and wall time per phase taken from tracing spans.
//!
//! Hot loops mark their phases with spans of target [`PHASE_TARGET`]
//! (`tracing::info_span!(target: PHASE_TARGET, "actor.sim")`). [`init`] installs, beside the
//! usual formatted log, a layer that adds up how long each such span was entered, per span
//! name; [`PhaseTimes::fractions`] turns that into the share of wall time per phase. The layer
//! sees the phase spans whatever `RUST_LOG` says, and the log never prints them.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tracing::Subscriber;
use tracing::span::Id;
use tracing_subscriber::layer::{Context, Layer, SubscriberExt as _};
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::util::SubscriberInitExt as _;
use tracing_subscriber::{EnvFilter, filter};

/// Target of the spans whose entered time is added up per name.
pub const PHASE_TARGET: &str = "tpsp::phase";

/// Entered time and entry count per phase span name, shared with the layer that fills it.
#[derive(Clone, Debug)]
pub struct PhaseTimes {
    inner: Arc<Mutex<Vec<PhaseTotal>>>,
    started: Instant,
}

/// What one phase added up to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PhaseTotal {
    pub name: &'static str,
    pub busy: Duration,
    pub entries: u64,
}

impl PhaseTimes {
    fn new() -> PhaseTimes {
        PhaseTimes { inner: Arc::default(), started: Instant::now() }
    }

    fn add(&self, name: &'static str, busy: Duration) {
        let mut v = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        match v.iter_mut().find(|t| t.name == name) {
            Some(t) => {
                t.busy += busy;
                t.entries += 1;
            }
            None => v.push(PhaseTotal { name, busy, entries: 1 }),
        }
    }

    /// Totals so far, in first-seen order.
    pub fn totals(&self) -> Vec<PhaseTotal> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Seconds spent in phase `name` so far.
    pub fn seconds(&self, name: &str) -> f64 {
        self.totals().iter().find(|t| t.name == name).map_or(0.0, |t| t.busy.as_secs_f64())
    }

    /// Wall time since [`init`].
    pub fn wall(&self) -> Duration {
        self.started.elapsed()
    }

    /// One line: each phase's share of the wall time, e.g. `actor.sim 41.2% · actor.inference 38.0%`.
    pub fn fractions(&self) -> String {
        let wall = self.wall().as_secs_f64().max(1e-9);
        let parts: Vec<String> =
            self.totals().iter().map(|t| format!("{} {:.1}%", t.name, 100.0 * t.busy.as_secs_f64() / wall)).collect();
        if parts.is_empty() { "no phase spans yet".to_string() } else { parts.join(" · ") }
    }
}

/// When a phase span was last entered.
struct Entered(Instant);

/// The layer behind [`PhaseTimes`].
struct PhaseLayer(PhaseTimes);

impl<S: Subscriber + for<'a> LookupSpan<'a>> Layer<S> for PhaseLayer {
    fn on_enter(&self, id: &Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id) {
            span.extensions_mut().replace(Entered(Instant::now()));
        }
    }

    fn on_exit(&self, id: &Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id)
            && let Some(Entered(t0)) = span.extensions_mut().remove::<Entered>()
        {
            self.0.add(span.name(), t0.elapsed());
        }
    }
}

/// The phase layer's filter: spans of [`PHASE_TARGET`] at any level.
fn phase_filter() -> filter::Targets {
    filter::Targets::new().with_target(PHASE_TARGET, tracing::Level::TRACE)
}

/// Where the formatted log goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogTo {
    /// Standard output, no colours (worker processes, whose output goes to log files).
    Stdout,
    /// Standard error (interactive commands whose stdout is their result).
    Stderr,
}

/// Install the global subscriber: a formatted log filtered by `RUST_LOG` (else
/// `default_filter`), and the phase-time layer. Returns the phase totals' handle.
pub fn init(default_filter: &str, to: LogTo) -> PhaseTimes {
    let env = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_filter));
    // The log does not see the phase spans (no span prefixes, no formatting work per span).
    let env = env.add_directive(format!("{PHASE_TARGET}=off").parse().expect("a valid directive"));
    let times = PhaseTimes::new();
    // A target filter with a level hint: other callsites stay statically disabled as before.
    let phases = PhaseLayer(times.clone()).with_filter(phase_filter());
    let registry = tracing_subscriber::registry().with(phases);
    match to {
        LogTo::Stdout => registry.with(tracing_subscriber::fmt::layer().with_ansi(false).with_filter(env)).init(),
        LogTo::Stderr => {
            registry.with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_filter(env)).init()
        }
    }
    times
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phase_spans_add_up_per_name() {
        let times = PhaseTimes::new();
        let layer = PhaseLayer(times.clone()).with_filter(phase_filter());
        let subscriber = tracing_subscriber::registry().with(layer);
        tracing::subscriber::with_default(subscriber, || {
            for _ in 0..3 {
                let _g = tracing::info_span!(target: PHASE_TARGET, "test.sleep").entered();
                std::thread::sleep(Duration::from_millis(10));
            }
            // Not a phase span: not counted.
            let _g = tracing::info_span!("other").entered();
            std::thread::sleep(Duration::from_millis(5));
        });
        let t = times.totals();
        assert_eq!(t.len(), 1, "{t:?}");
        assert_eq!((t[0].name, t[0].entries), ("test.sleep", 3));
        assert!(t[0].busy >= Duration::from_millis(30), "{:?}", t[0].busy);
        assert!(times.seconds("test.sleep") >= 0.03 && times.seconds("missing") == 0.0);
        assert!(times.fractions().starts_with("test.sleep "), "{}", times.fractions());
    }
}

//! `damage-monitor bench`: the scorer tick measured on this computer, alone and inside the
//! daemon while it ingests 200 Hz MAVLink on loopback, and how often the CPU is taken away.
//!
//! Allocations per tick are counted by [`CountingAlloc`], which the full binary installs as
//! its global allocator (the lean onboard build, which has no `bench`, does not).

use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::config::Config;
use crate::daemon::{Daemon, DaemonError};
use crate::ingest::Continuity;
use crate::model::Model;
use crate::replay::{AutopilotEncoder, Pacing, WireFormat, send_flight};
use crate::scorer::{CpuGaps, GAP_THRESHOLDS_US, ScorerCore};
use crate::sim::{self, DesignPoint, FlightSpec, SimError};
use crate::stats::{Spread, percentiles};
use crate::telemetry::DamageCase;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

/// A global allocator that counts every allocation and forwards to the system allocator (one
/// relaxed atomic add per allocation), so `bench` can report allocations per tick.
#[derive(Debug)]
pub struct CountingAlloc;

// SAFETY: every call is forwarded unchanged to the system allocator; the counter never
// allocates.
#[allow(unsafe_code)]
unsafe impl std::alloc::GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded with the caller's layout.
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded with the caller's layout. The system's own zeroed allocation
        // leaves a large block's pages to be zeroed as they are touched (the default would
        // write every byte at once, committing a training window matrix before it is filled).
        unsafe { std::alloc::System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: forwarded with the caller's pointer and layout.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded with the caller's arguments.
        unsafe { std::alloc::System.realloc(ptr, layout, new) }
    }
}

/// Allocations counted so far by [`CountingAlloc`] (0 where it is not the global allocator).
pub fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Ticks of the scorer alone (at least 1).
    pub ticks: usize,
    /// Seconds of the live daemon (0: skip), at most 3600.
    pub seconds: f64,
    /// Seconds of spinning on the clock to count the CPU's gaps (0: skip), at most 3600.
    pub gap_seconds: f64,
    /// `scorer.cpu` for the live daemon.
    pub scorer_cpu: Option<usize>,
    /// `scorer.realtime_priority` for the live daemon.
    pub realtime_priority: Option<u8>,
    /// `scorer.prewarm_us` for the live daemon (default: the configuration's).
    pub prewarm_us: Option<f64>,
}

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The options are out of range (exit 64).
    #[error("{0}")]
    Options(String),
    /// The benchmark flight could not be simulated.
    #[error("cannot simulate the benchmark flight: {0}")]
    Sim(#[from] SimError),
    /// The live daemon did not start.
    #[error(transparent)]
    Daemon(#[from] DaemonError),
    /// A socket or the scratch folder.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

/// The model measured.
#[derive(Debug, Clone, Serialize)]
pub struct ModelShape {
    /// Grid rate, Hz.
    pub rate_hz: f64,
    /// PCA components.
    pub components: usize,
    /// The basis's precision (`f32` or `f16`).
    pub basis: &'static str,
    /// Trees.
    pub trees: usize,
    /// Features per window.
    pub features: usize,
}

/// The scorer alone, one new window per tick.
#[derive(Debug, Clone, Serialize)]
pub struct Alone {
    /// Ticks timed.
    pub ticks: usize,
    /// Windows scored by the timed ticks.
    pub windows_scored: u64,
    /// Of them, scored by a gated model's rough-air member.
    pub rough_windows: u64,
    /// Tick compute median, us.
    pub median_us: f64,
    /// 99th percentile, us.
    pub p99_us: f64,
    /// Longest, us.
    pub max_us: f64,
    /// Allocations per tick (0 on the tick path).
    pub allocations_per_tick: f64,
    /// The median's share of the tick budget.
    pub budget_share_median: f64,
}

/// The daemon ingesting a 200 Hz MAVLink flight on loopback in real time.
#[derive(Debug, Clone, Serialize)]
pub struct Live {
    /// Seconds streamed.
    pub seconds: f64,
    /// Datagrams sent.
    pub datagrams_sent: u64,
    /// Samples on the grid.
    pub samples: u64,
    /// Ticks.
    pub ticks: u64,
    /// Ticks over their period.
    pub overruns: u64,
    /// Ticks skipped.
    pub skipped_ticks: u64,
    /// Windows scored.
    pub windows_scored: u64,
    /// Ticks that scored two windows.
    pub catch_up_ticks: u64,
    /// Windows dropped unscored.
    pub lagged_windows: u64,
    /// Tick compute, us.
    pub tick_compute_us: Spread,
    /// Compute of the ticks that scored exactly one window, us.
    pub tick_compute_one_window_us: Spread,
    /// Tick lateness, us.
    pub tick_lateness_us: Spread,
    /// Samples the ring dropped.
    pub ring_drops: u64,
}

/// How often the CPU stopped a thread that only reads the clock.
#[derive(Debug, Clone, Serialize)]
pub struct Gaps {
    /// Seconds observed.
    pub seconds: f64,
    /// The gap lengths counted, us.
    pub thresholds_us: [f64; GAP_THRESHOLDS_US.len()],
    /// Gaps longer than each threshold.
    pub counts: [u64; GAP_THRESHOLDS_US.len()],
    /// The same per second.
    pub per_second: [f64; GAP_THRESHOLDS_US.len()],
    /// The longest gap, us.
    pub longest_us: f64,
    /// Share of the time lost in gaps.
    pub lost_share: f64,
}

/// What `bench` measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// The model.
    pub model: ModelShape,
    /// The tick period, us.
    pub tick_budget_us: f64,
    /// The scorer alone (a gated model: its calm-air member, which the benchmark flight's still
    /// air chooses).
    pub scorer_alone: Alone,
    /// A gated model's scorer alone with its rough-air member scoring: the same flight with the
    /// gate's command channel stepping by twice the gate's rise every sample.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scorer_alone_rough: Option<Alone>,
    /// The live daemon, if run.
    pub daemon_live: Option<Live>,
    /// The CPU's gaps, if counted.
    pub cpu_gaps: Option<Gaps>,
}

/// Run the benchmark.
///
/// # Errors
/// [`BenchError::Options`] for options out of range; otherwise what stopped it.
pub fn run(model: Arc<Model>, o: &BenchOptions) -> Result<BenchReport, BenchError> {
    let within = |v: f64| v.is_finite() && (0.0..=3600.0).contains(&v);
    if o.ticks == 0 || !within(o.seconds) || !within(o.gap_seconds) {
        return Err(BenchError::Options(
            "--ticks must be at least 1, and --seconds and --gap-seconds within 0..=3600".into(),
        ));
    }
    let budget_us = model.tick_period_s * 1e6;
    let scorer_alone = alone(&model, o.ticks, budget_us, None)?;
    let scorer_alone_rough = match &model.gated {
        Some(g) => Some(alone(&model, o.ticks, budget_us, Some(g.gate))?),
        None => None,
    };
    let daemon_live = if o.seconds > 0.0 {
        Some(live(&model, o)?)
    } else {
        None
    };
    let cpu_gaps = (o.gap_seconds > 0.0).then(|| {
        let g = CpuGaps::measure(Duration::from_secs_f64(o.gap_seconds));
        Gaps {
            seconds: g.seconds,
            thresholds_us: GAP_THRESHOLDS_US,
            counts: g.counts,
            per_second: g.per_second(),
            longest_us: g.longest_us,
            lost_share: g.lost_share(),
        }
    });
    Ok(BenchReport {
        model: ModelShape {
            rate_hz: model.sample_rate_hz,
            components: model.projection.n_components(),
            basis: model.projection.precision_name(),
            trees: model.forest.n_trees(),
            features: model.features.n_features(),
        },
        tick_budget_us: budget_us,
        scorer_alone,
        scorer_alone_rough,
        daemon_live,
        cpu_gaps,
    })
}

/// The scorer alone: a full window, then per tick the tick's worth of new samples (10 at
/// 200 Hz and 20 Hz) and one tick, as in flight: each tick scores a new window, so the branch
/// predictors cannot learn one window's forest paths. The flight (60 s past the window) is
/// replayed from its start, time running on, when the ticks outlast it. With `rough`, the
/// gate's command channel steps by twice its rise from each sample to the next, so that a gated
/// model's rough-air member scores every window.
fn alone(
    model: &Arc<Model>,
    ticks: usize,
    budget_us: f64,
    rough: Option<crate::model::gate::Gate>,
) -> Result<Alone, BenchError> {
    let mut spec = FlightSpec::paper(DesignPoint::from_seed(1), DamageCase::Nominal);
    spec.rate_hz = model.sample_rate_hz;
    spec.duration_s = model.window_s + 60.0;
    let mut f = sim::simulate(&spec)?.flight;
    if let Some(g) = rough {
        let c = usize::from(g.channel);
        for (i, s) in f.samples.iter_mut().enumerate() {
            if let Some(v) = s.get_mut(c) {
                *v += if i % 2 == 0 {
                    g.rise as f64
                } else {
                    -(g.rise as f64)
                };
            }
        }
    }
    let mut core = ScorerCore::new(model.clone(), f64::INFINITY);
    let w = model.window_samples();
    for i in 0..w {
        core.push(f.time_s(i), &f.samples[i], Continuity::Continuous);
    }
    // The first window, not timed: each timed tick then scores the one window its samples end.
    core.tick(f.time_s(w - 1));
    let rough_before = core.rough_windows;
    // Samples pushed (grid index) and the next flight sample to replay.
    let (mut pushed, mut next) = (w as u64, w);
    let mut us = Vec::with_capacity(ticks);
    // Nothing else runs in this process now, so every allocation counted is the tick's.
    let allocs_before = allocations();
    for k in 1..=ticks {
        // Up to this tick's boundary: one window ends per tick at any sample rate.
        let due =
            w as u64 - 1 + (k as f64 * model.tick_period_s * model.sample_rate_hz).round() as u64;
        while pushed <= due {
            if next == f.samples.len() {
                next = 0;
            }
            let t = pushed as f64 / model.sample_rate_hz;
            core.push(t, &f.samples[next], Continuity::Continuous);
            next += 1;
            pushed += 1;
        }
        let t0 = Instant::now();
        let o = core.tick((pushed - 1) as f64 / model.sample_rate_hz);
        std::hint::black_box(o);
        us.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let allocs = allocations() - allocs_before;
    let s = percentiles(&mut us);
    Ok(Alone {
        ticks,
        windows_scored: core.windows_scored - 1,
        rough_windows: core.rough_windows - rough_before,
        median_us: s.median,
        p99_us: s.p99,
        max_us: s.max,
        allocations_per_tick: allocs as f64 / ticks as f64,
        budget_share_median: s.median / budget_us,
    })
}

/// The daemon with its default configuration on loopback, a nominal flight streamed to it.
fn live(model: &Arc<Model>, o: &BenchOptions) -> Result<Live, BenchError> {
    let io = |what: &'static str| move |source| BenchError::Io { what, source };
    let dir: PathBuf =
        std::env::temp_dir().join(format!("damage-monitor-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(io("cannot create the scratch folder"))?;
    let mut cfg = Config::default();
    cfg.ingest.listen = "udpin:127.0.0.1:0".into();
    cfg.alerts.file = dir.join("alerts.jsonl");
    cfg.scorer.cpu = o.scorer_cpu;
    cfg.scorer.realtime_priority = o.realtime_priority;
    if let Some(w) = o.prewarm_us {
        cfg.scorer.prewarm_us = w;
    }
    if let Some(p) = cfg.problems().into_iter().next() {
        return Err(BenchError::Options(p));
    }
    let d = Daemon::start(&cfg, model.clone())?;
    let mut spec = FlightSpec::paper(DesignPoint::from_seed(1), DamageCase::Nominal);
    spec.duration_s = o.seconds;
    let sent = sim::simulate(&spec)
        .map_err(BenchError::from)
        .and_then(|run| {
            let sock =
                std::net::UdpSocket::bind("127.0.0.1:0").map_err(io("cannot bind the sender"))?;
            send_flight(
                &sock,
                d.local_addr(),
                &run.flight,
                WireFormat::Mavlink,
                Pacing::default(),
                &mut AutopilotEncoder::new(1),
            )
            .map_err(io("cannot send the flight"))
        });
    let r = d.stop();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(Live {
        seconds: o.seconds,
        datagrams_sent: sent?,
        samples: r.ingest.samples,
        ticks: r.ticks,
        overruns: r.overruns,
        skipped_ticks: r.skipped_ticks,
        windows_scored: r.windows_scored,
        catch_up_ticks: r.catch_up_ticks,
        lagged_windows: r.lagged_windows,
        tick_compute_us: r.tick_compute_us,
        tick_compute_one_window_us: r.tick_compute_one_window_us,
        tick_lateness_us: r.tick_lateness_us,
        ring_drops: r.ring_drops,
    })
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let a = &self.scorer_alone;
        writeln!(
            f,
            "scorer alone, {} ticks: median {:.1} us, p99 {:.1} us, max {:.1} us ({:.3} % of the {:.0} us budget at the median), {} allocations per tick",
            a.ticks,
            a.median_us,
            a.p99_us,
            a.max_us,
            100.0 * a.budget_share_median,
            self.tick_budget_us,
            a.allocations_per_tick
        )?;
        if let Some(r) = &self.scorer_alone_rough {
            writeln!(
                f,
                "  (a gated model: that is its calm-air member) rough-air member alone, {} ticks: median {:.1} us, p99 {:.1} us, max {:.1} us, {} allocations per tick",
                r.ticks, r.median_us, r.p99_us, r.max_us, r.allocations_per_tick
            )?;
        }
        if let Some(l) = &self.daemon_live {
            writeln!(
                f,
                "daemon ingesting 200 Hz MAVLink for {} s: {} ticks, {} overruns, {} skipped; {} windows scored, {} ticks catching up, {} windows lagged; compute median/p99/max {:.1}/{:.1}/{:.1} us (ticks that scored one window: {:.1}/{:.1}/{:.1} us); lateness median/p99/max {:.0}/{:.0}/{:.0} us; ring drops {}",
                l.seconds,
                l.ticks,
                l.overruns,
                l.skipped_ticks,
                l.windows_scored,
                l.catch_up_ticks,
                l.lagged_windows,
                l.tick_compute_us.median,
                l.tick_compute_us.p99,
                l.tick_compute_us.max,
                l.tick_compute_one_window_us.median,
                l.tick_compute_one_window_us.p99,
                l.tick_compute_one_window_us.max,
                l.tick_lateness_us.median,
                l.tick_lateness_us.p99,
                l.tick_lateness_us.max,
                l.ring_drops
            )?;
        }
        if let Some(g) = &self.cpu_gaps {
            let thresholds: Vec<String> = g.thresholds_us.iter().map(|t| t.to_string()).collect();
            // Whole counts for the common gaps, a decimal for the rare long ones.
            let rates: Vec<String> = g
                .per_second
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    if i < 3 {
                        format!("{r:.0}")
                    } else {
                        format!("{r:.1}")
                    }
                })
                .collect();
            writeln!(
                f,
                "this CPU, spinning on the clock for {:.0} s, stopped for over {} us {} times a second (longest {:.0} us, {:.2} % of the time lost)",
                g.seconds,
                thresholds.join("/"),
                rates.join("/"),
                g.longest_us,
                100.0 * g.lost_share
            )?;
        }
        Ok(())
    }
}

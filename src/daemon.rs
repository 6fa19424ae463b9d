//! The onboard service: the I/O shell around the pure core.
//!
//! Three threads, one way:
//!
//! ```text
//! ingest thread:  link (UDP, TCP, serial) -> ingest::Pipeline (decode MAVLink / native,
//!                   assemble, resample) -> optional .tlog recording
//!                   -> ring (bounded lock-free queue; WhenFull::DropNewest on the wall clock,
//!                      WhenFull::Block on the telemetry clock; drops counted)
//! scorer thread:  wall clock: absolute 20 Hz schedule: drain ring -> ScorerCore::tick
//!                 telemetry clock: a tick whenever telemetry time passes the next tick time
//!                   -> event queue (bounded, drop-newest when full, counted)
//! alert thread:   event -> alert log (fsync) -> STATUSTEXT to the autopilot and every peer;
//!                   latched alert repeated; own HEARTBEAT at 1 Hz; optional NAMED_VALUE_FLOAT
//!                   probabilities and MAV_CMD_SET_MESSAGE_INTERVAL requests
//! ```
//!
//! [`Daemon::start`] takes the configuration and the model and returns a handle; [`run`]
//! blocks until its shutdown token is triggered. Both stop the same way: ingest stops, the
//! scorer finishes its tick, the alert thread flushes what it has, and the report comes back.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam::channel::{Receiver, Sender, TrySendError, bounded};
use mavlink::dialects::ardupilotmega::MavSeverity;

use crate::alert::{self, AlertLog, AlertRecord, Framer};
use crate::config::{Clock, Config, parse_listen};
use crate::ingest::{Continuity, Counters, Pipeline};
use crate::link::{self, LinkRx, LinkTx};
use crate::model::Model;
use crate::model::rule::MAX_CLASSES;
use crate::replay::tlog::{self, Recorder};
use crate::ring::{Ring, WhenFull};
use crate::scorer::{Detection, MonitorState, ScorerCore, TelemetryClock, TickOutcome};
use crate::telemetry::Sample;
/// A shutdown token: cheap to clone, triggered once.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// A token not yet triggered.
    pub fn new() -> Shutdown {
        Shutdown::default()
    }
    /// Ask everything to stop.
    pub fn trigger(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
    /// Whether a stop was asked for.
    pub fn is_triggered(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
    /// The flag itself, for a signal handler to set.
    pub fn flag(&self) -> Arc<AtomicBool> {
        self.0.clone()
    }
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The configuration is unusable.
    #[error("{0}")]
    Config(String),
    /// A socket or file could not be opened.
    #[error("{what}: {source}")]
    Io {
        /// What was being opened.
        what: String,
        /// The error.
        source: std::io::Error,
    },
}

/// One sample handed from ingest to the scorer.
#[derive(Debug, Clone, Copy)]
struct Handoff {
    t: f64,
    sample: Sample,
    continuity: Continuity,
}

/// Something the scorer tells the alert thread.
#[derive(Debug, Clone, Copy)]
enum Event {
    State(MonitorState),
    Damage(Detection),
    /// Class probabilities of one scored window (telemetry time of its last sample).
    Proba(f64, [f32; MAX_CLASSES]),
}

/// What the daemon did, returned when it stops.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Report {
    /// Ingest counters.
    pub ingest: Counters,
    /// Samples made stale by a missing message group.
    pub stale_samples: u64,
    /// Samples dropped because the ring was full.
    pub ring_drops: u64,
    /// Times ingest waited for the scorer (telemetry clock only).
    pub ring_waits: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks whose compute exceeded the tick period.
    pub overruns: u64,
    /// Windows scored: one per tick period of telemetry, whichever tick scored it.
    pub windows_scored: u64,
    /// Windows dropped unscored: the scorer fell more than
    /// [`crate::scorer::MAX_PENDING_WINDOWS`] periods behind the telemetry, or it went stale
    /// while they waited.
    pub lagged_windows: u64,
    /// Ticks that scored two windows, catching up after the telemetry arrived late.
    pub catch_up_ticks: u64,
    /// Ticks skipped because the scorer woke too late for them (wall clock) or inside a long
    /// silence (telemetry clock).
    pub skipped_ticks: u64,
    /// Ticks that woke more than 1 ms late.
    pub late_ticks: u64,
    /// Tick compute time, microseconds: median, 99th percentile, maximum.
    pub tick_compute_us: [f64; 3],
    /// Tick lateness, microseconds: median, 99th percentile, maximum (0 on the telemetry
    /// clock).
    pub tick_lateness_us: [f64; 3],
    /// Events dropped because the alert queue was full.
    pub event_drops: u64,
    /// Damage alerts written and sent (first sends, not repeats).
    pub damage_alerts: u64,
    /// STATUSTEXT frames sent (alerts, repeats, state changes).
    pub statustext_sent: u64,
    /// Alert-log writes that failed.
    pub alert_log_errors: u64,
    /// Link read errors other than timeouts.
    pub link_read_errors: u64,
    /// TCP connections made or UDP peers first heard from.
    pub link_connections: u64,
    /// Frames recorded to the .tlog.
    pub recorded_frames: u64,
    /// Recording write errors.
    pub record_errors: u64,
    /// Final state.
    pub state: Option<MonitorState>,
    /// Latched detection at the end: class, probability, telemetry time.
    pub detection: Option<(String, f32, f64)>,
    /// Every damage alert the scorer raised: class, probability, telemetry time.
    pub alerts: Vec<(String, f32, f64)>,
    /// Why the telemetry could not be (fully) used ([`Pipeline::diagnosis`]); empty when every
    /// ATTITUDE made a sample.
    pub diagnosis: Vec<String>,
}

/// A running daemon.
#[derive(Debug)]
pub struct Daemon {
    local: SocketAddr,
    shutdown: Shutdown,
    ingest: Option<JoinHandle<IngestStats>>,
    scorer: Option<JoinHandle<ScorerStats>>,
    alerts: Option<JoinHandle<AlertStats>>,
    ring: Arc<Ring<Handoff>>,
}

#[derive(Debug, Default)]
struct IngestStats {
    counters: Counters,
    stale: u64,
    diagnosis: Vec<String>,
    read_errors: u64,
    connections: u64,
    recorded: u64,
    record_errors: u64,
}

#[derive(Debug, Default)]
struct ScorerStats {
    ticks: u64,
    windows_scored: u64,
    lagged_windows: u64,
    catch_up_ticks: u64,
    overruns: u64,
    skipped: u64,
    late: u64,
    compute_us: Vec<f64>,
    lateness_us: Vec<f64>,
    event_drops: u64,
    state: Option<MonitorState>,
    detection: Option<Detection>,
    alerts: Vec<Detection>,
}

#[derive(Debug, Default)]
struct AlertStats {
    damage_alerts: u64,
    statustext_sent: u64,
    log_errors: u64,
}

/// Median, 99th percentile and maximum (sorts in place, unstable: no allocation).
pub fn percentiles(v: &mut [f64]) -> [f64; 3] {
    v.sort_unstable_by(f64::total_cmp);
    let q = |p: f64| {
        if v.is_empty() {
            f64::NAN
        } else {
            v[((v.len() - 1) as f64 * p).round() as usize]
        }
    };
    [q(0.5), q(0.99), v.last().copied().unwrap_or(f64::NAN)]
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// Pin the calling thread to `cpu` (`only`) or to every CPU but `cpu` (not `only`). Linux
/// only; elsewhere, or if the kernel refuses, it logs and carries on unpinned.
fn pin(cpu: usize, only: bool) {
    #[cfg(target_os = "linux")]
    {
        use nix::sched::{CpuSet, sched_setaffinity};
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut set = CpuSet::new();
        let ok = (0..n)
            .filter(|&c| (c == cpu) == only)
            .map(|c| set.set(c).is_ok())
            .fold(false, |a, b| a | b);
        if ok && let Err(e) = sched_setaffinity(nix::unistd::Pid::from_raw(0), &set) {
            tracing::warn!(cpu, error = %e, "Cannot set the thread's CPU affinity");
        }
    }
    #[cfg(not(target_os = "linux"))]
    tracing::warn!(cpu, only, "CPU pinning is only supported on Linux");
}

/// Put the calling thread under SCHED_FIFO at `priority`. Linux only; if the kernel refuses
/// (no CAP_SYS_NICE and RLIMIT_RTPRIO too low), it logs and carries on.
fn realtime(priority: u8) {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: i32::from(priority),
        };
        // SAFETY: `param` is a valid sched_param that outlives the call; pid 0 is this thread.
        #[allow(unsafe_code)]
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc != 0 {
            let e = std::io::Error::last_os_error();
            tracing::warn!(priority, error = %e, "Cannot run the scorer under SCHED_FIFO (needs CAP_SYS_NICE or LimitRTPRIO)");
        } else {
            tracing::info!(priority, "Scorer thread runs under SCHED_FIFO");
        }
    }
    #[cfg(not(target_os = "linux"))]
    tracing::warn!(priority, "Real-time scheduling is only supported on Linux");
}

fn spawn<T: Send + 'static>(
    name: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, DaemonError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|source| DaemonError::Io {
            what: format!("{name} thread"),
            source,
        })
}

impl Daemon {
    /// Open the link and the alert log (and the recording), and start the threads.
    ///
    /// # Errors
    /// [`DaemonError::Config`] for a bad configuration, [`DaemonError::Io`] if the link, the
    /// alert log or the recording cannot be opened.
    pub fn start(config: &Config, model: Arc<Model>) -> Result<Daemon, DaemonError> {
        let problems = config.problems();
        if !problems.is_empty() {
            return Err(DaemonError::Config(problems.join("; ")));
        }
        let endpoint = parse_listen(&config.ingest.listen).map_err(DaemonError::Config)?;
        let (rx, tx, local) = link::open(&endpoint).map_err(|e| DaemonError::Io {
            what: format!("cannot open the telemetry link {}", e.endpoint),
            source: e.source,
        })?;
        if endpoint.is_exposed() {
            tracing::warn!(link = %endpoint, "The telemetry link is not on loopback: telemetry from the network is accepted and alerts go onto it");
        }
        let log = AlertLog::open(&config.alerts.file).map_err(|source| DaemonError::Io {
            what: format!("cannot open the alert log {}", config.alerts.file.display()),
            source,
        })?;
        let recorder = match &config.record.path {
            Some(p) => Some(
                Recorder::open(p, config.record.rotate_bytes, config.record.keep_files).map_err(
                    |source| DaemonError::Io {
                        what: format!("cannot open the telemetry recording {}", p.display()),
                        source,
                    },
                )?,
            ),
            None => None,
        };

        let shutdown = Shutdown::new();
        let when_full = match config.scorer.clock {
            Clock::Wall => WhenFull::DropNewest,
            Clock::Telemetry => WhenFull::Block,
        };
        let ring = Arc::new(Ring::<Handoff>::new(
            config.ingest.queue_capacity,
            when_full,
        ));
        let (etx, erx) = bounded::<Event>(1024);

        let signing_key = match &config.ingest.signing_key_file {
            Some(k) => Some(crate::config::load_signing_key(k).map_err(DaemonError::Config)?),
            None => None,
        };
        let ingest = {
            let (ring, sd) = (ring.clone(), shutdown.clone());
            let mut pipeline = Pipeline::new(
                config.ingest.autopilot_system_id,
                model.sample_rate_hz,
                config.ingest.stale_s,
                config.ingest.max_gap_s,
            );
            if let (Some(key), Some(k)) = (signing_key, &config.ingest.signing_key_file) {
                pipeline = pipeline.require_signing(key);
                tracing::info!(key_file = %k.display(), "MAVLink 2 signing: required on the telemetry link, and every frame sent is signed");
            }
            let cpu = config.scorer.cpu;
            spawn("ingest", move || {
                if let Some(c) = cpu {
                    pin(c, false);
                }
                ingest_loop(rx, pipeline, recorder, &ring, &sd)
            })?
        };
        let scorer = {
            let (ring, sd) = (ring.clone(), shutdown.clone());
            let cfg = config.scorer.clone();
            let proba = config.alerts.named_value_float;
            let model = model.clone();
            spawn("scorer", move || {
                if let Some(c) = cfg.cpu {
                    pin(c, true);
                }
                if let Some(p) = cfg.realtime_priority {
                    realtime(p);
                }
                match cfg.clock {
                    Clock::Wall => wall_loop(model, &cfg, proba, &ring, &etx, &sd),
                    Clock::Telemetry => telemetry_loop(model, &cfg, proba, &ring, &etx, &sd),
                }
            })?
        };
        let alerts = {
            let cfg = config.alerts.clone();
            let autopilot = config.ingest.autopilot_system_id;
            let rate = config.ingest.request_message_rate_hz;
            let sd = shutdown.clone();
            let cpu = config.scorer.cpu;
            let mut framer = Framer::new(cfg.system_id);
            if let Some(key) = signing_key {
                framer = framer.signed(key);
            }
            spawn("alerts", move || {
                if let Some(c) = cpu {
                    pin(c, false);
                }
                let out = AlertOut {
                    log,
                    link: tx,
                    framer,
                };
                alert_loop(out, &cfg, autopilot, rate, &erx, &sd)
            })?
        };
        tracing::info!(link = %endpoint, %local, clock = ?config.scorer.clock, window = model.window_samples(), rate_hz = model.sample_rate_hz, "Monitoring started");
        Ok(Daemon {
            local,
            shutdown,
            ingest: Some(ingest),
            scorer: Some(scorer),
            alerts: Some(alerts),
            ring,
        })
    }

    /// The local address of the link (UDP: where telemetry goes; TCP listener: where clients
    /// connect; otherwise unspecified).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// A token that stops this daemon.
    pub fn shutdown_token(&self) -> Shutdown {
        self.shutdown.clone()
    }

    /// Stop and report.
    pub fn stop(mut self) -> Report {
        self.shutdown.trigger();
        let i = self
            .ingest
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let mut s = self
            .scorer
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let a = self
            .alerts
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let d = |d: &Detection| (d.class.name().to_string(), d.probability, d.telemetry_t_s);
        Report {
            ingest: i.counters,
            stale_samples: i.stale,
            diagnosis: i.diagnosis,
            ring_drops: self.ring.drops(),
            ring_waits: self.ring.waits(),
            ticks: s.ticks,
            overruns: s.overruns,
            windows_scored: s.windows_scored,
            lagged_windows: s.lagged_windows,
            catch_up_ticks: s.catch_up_ticks,
            skipped_ticks: s.skipped,
            late_ticks: s.late,
            tick_compute_us: percentiles(&mut s.compute_us),
            tick_lateness_us: percentiles(&mut s.lateness_us),
            event_drops: s.event_drops,
            damage_alerts: a.damage_alerts,
            statustext_sent: a.statustext_sent,
            alert_log_errors: a.log_errors,
            link_read_errors: i.read_errors,
            link_connections: i.connections,
            recorded_frames: i.recorded,
            record_errors: i.record_errors,
            state: s.state,
            detection: s.detection.as_ref().map(d),
            alerts: s.alerts.iter().map(d).collect(),
        }
    }
}

/// Run until `shutdown` is triggered, calling `ready` once the link is open and the threads
/// run, and `alive` every 20 ms while running (the service's watchdog ping).
///
/// # Errors
/// As [`Daemon::start`].
pub fn run(
    config: &Config,
    model: Arc<Model>,
    shutdown: Shutdown,
    ready: impl FnOnce(SocketAddr),
    mut alive: impl FnMut(),
) -> Result<Report, DaemonError> {
    let d = Daemon::start(config, model)?;
    ready(d.local_addr());
    while !shutdown.is_triggered() {
        std::thread::sleep(Duration::from_millis(20));
        alive();
    }
    Ok(d.stop())
}

fn ingest_loop(
    mut rx: LinkRx,
    mut pipeline: Pipeline,
    mut recorder: Option<Recorder>,
    ring: &Ring<Handoff>,
    shutdown: &Shutdown,
) -> IngestStats {
    let mut rejects = RejectLog::default();
    // A stream break whose sample was dropped (ring full) rides on the next sample instead.
    let mut carry: Option<Continuity> = None;
    let mut restarts = (0u64, 0u64);
    // Unusable telemetry is diagnosed at once, then at most once a minute while it lasts.
    let mut unusable = (0u64, None::<Instant>);
    while !shutdown.is_triggered() {
        let rec = &mut recorder;
        rx.poll(
            &mut pipeline,
            |frame| {
                if let Some(r) = rec.as_mut() {
                    r.record(tlog::now_us(), frame);
                }
            },
            |t, s, continuity| {
                let continuity = match continuity {
                    Continuity::Continuous => carry.take().unwrap_or(Continuity::Continuous),
                    // A carried break waits for the next real sample.
                    other => other,
                };
                let h = Handoff {
                    t,
                    sample: *s,
                    continuity,
                };
                let restart = matches!(continuity, Continuity::Gap | Continuity::TimeJump);
                if !ring.push(h, shutdown) && restart {
                    carry = Some(continuity);
                }
            },
        );
        let c = &pipeline.counters;
        if (c.gaps, c.time_jumps) != restarts {
            restarts = (c.gaps, c.time_jumps);
            tracing::info!(
                gaps = c.gaps,
                time_jumps = c.time_jumps,
                "Telemetry stream restarted"
            );
        }
        rejects.note(c);
        let stale = pipeline.assembler.stale;
        if stale != unusable.0
            && unusable
                .1
                .is_none_or(|t| t.elapsed() >= Duration::from_secs(60))
        {
            let since = stale - unusable.0;
            unusable = (stale, Some(Instant::now()));
            tracing::warn!(
                total = stale,
                since_last_report = since,
                diagnosis = %pipeline.diagnosis().join("; "),
                "Telemetry arrives but makes no sample"
            );
        }
    }
    let mut stats = IngestStats {
        counters: pipeline.counters,
        stale: pipeline.assembler.stale,
        diagnosis: pipeline.diagnosis(),
        read_errors: rx.read_errors,
        connections: rx.connections,
        ..IngestStats::default()
    };
    if let Some(mut r) = recorder {
        if let Err(e) = r.sync() {
            r.errors += 1;
            tracing::error!(error = %e, path = %r.path().display(), "Cannot sync the telemetry recording");
        }
        stats.recorded = r.frames;
        stats.record_errors = r.errors;
    }
    stats
}

/// Logs rejected input once per kind, then at most once a minute per kind with the count since.
#[derive(Debug, Default)]
struct RejectLog {
    last: [u64; 11],
    logged_at: [Option<Instant>; 11],
}

impl RejectLog {
    fn note(&mut self, c: &Counters) {
        let now = [
            c.garbage_bytes,
            c.truncated,
            c.bad_crc,
            c.unknown_message,
            c.parse_error,
            c.wrong_system,
            c.non_finite,
            c.bad_native,
            c.out_of_order,
            c.unsigned,
            c.bad_signature,
        ];
        const KIND: [&str; 11] = [
            "garbage bytes",
            "truncated frames",
            "frames with a bad CRC",
            "unknown messages",
            "unparsable payloads",
            "frames from another system",
            "non-finite values",
            "bad native frames",
            "out-of-order or duplicated samples",
            "unsigned frames (signing required)",
            "frames with a bad signature",
        ];
        for k in 0..11 {
            if now[k] == self.last[k] {
                continue;
            }
            let due = self.logged_at[k].is_none_or(|t| t.elapsed() >= Duration::from_secs(60));
            if due {
                tracing::warn!(
                    total = now[k],
                    since_last_report = now[k] - self.last[k],
                    "Rejected telemetry: {}",
                    KIND[k]
                );
                self.last[k] = now[k];
                self.logged_at[k] = Some(Instant::now());
            }
        }
    }
}

/// Tick bookkeeping shared by both clocks: bounded statistics, the summary line and the
/// events for the alert thread. Nothing here allocates after construction.
struct Book<'a> {
    stats: ScorerStats,
    keep: usize,
    window_compute: Vec<f64>,
    window_late: Vec<f64>,
    per_summary: usize,
    period: Duration,
    tx: &'a Sender<Event>,
    proba: bool,
    ring: &'a Ring<Handoff>,
    summary_interval_s: f64,
    last_summary: Instant,
}

impl<'a> Book<'a> {
    fn new(
        period: Duration,
        summary_interval_s: f64,
        proba: bool,
        tx: &'a Sender<Event>,
        ring: &'a Ring<Handoff>,
    ) -> Book<'a> {
        // Bounded statistics: the last hour of ticks, overwritten in a ring.
        let keep = ((3600.0 / period.as_secs_f64()) as usize).clamp(1, 1 << 20);
        let per_summary =
            ((summary_interval_s / period.as_secs_f64()).ceil() as usize).clamp(1, 1 << 20);
        let mut stats = ScorerStats::default();
        stats.compute_us.reserve(keep);
        stats.lateness_us.reserve(keep);
        // Room for every alert of a long run without reallocating on the tick path.
        stats.alerts.reserve(4096);
        Book {
            stats,
            keep,
            window_compute: Vec::with_capacity(per_summary),
            window_late: Vec::with_capacity(per_summary),
            per_summary,
            period,
            tx,
            proba,
            ring,
            summary_interval_s,
            last_summary: Instant::now(),
        }
    }

    fn send(&mut self, e: Event) {
        if let Err(TrySendError::Full(_)) = self.tx.try_send(e) {
            self.stats.event_drops += 1;
        }
    }

    /// Account for one tick and pass on what it decided.
    fn tick(&mut self, core: &ScorerCore, out: &TickOutcome, compute: Duration, late: Duration) {
        let st = &mut self.stats;
        st.ticks += 1;
        st.windows_scored = core.windows_scored;
        st.lagged_windows = core.lagged_windows;
        st.catch_up_ticks += u64::from(out.scored[1].is_some());
        let cu = compute.as_secs_f64() * 1e6;
        let lu = late.as_secs_f64() * 1e6;
        if st.compute_us.len() < self.keep {
            st.compute_us.push(cu);
            st.lateness_us.push(lu);
        } else {
            let i = (st.ticks as usize) % self.keep;
            st.compute_us[i] = cu;
            st.lateness_us[i] = lu;
        }
        if self.window_compute.len() < self.per_summary {
            self.window_compute.push(cu);
            self.window_late.push(lu);
        }
        if late > Duration::from_millis(1) {
            st.late += 1;
        }
        if compute > self.period {
            st.overruns += 1;
            tracing::warn!(
                tick = st.ticks,
                compute_us = cu,
                lateness_us = lu,
                "Tick overran its deadline"
            );
        }
        st.state = Some(out.state);
        st.detection = core.latched();
        if out.changed_from.is_some() {
            self.send(Event::State(out.state));
        }
        if let Some(d) = out.detection {
            if self.stats.alerts.len() < self.stats.alerts.capacity() {
                self.stats.alerts.push(d);
            }
            self.send(Event::Damage(d));
        }
        if self.proba {
            for w in out.scored.iter().flatten() {
                self.send(Event::Proba(w.end_t_s, w.proba));
            }
        }
        if self.last_summary.elapsed().as_secs_f64() >= self.summary_interval_s {
            self.last_summary = Instant::now();
            let [c50, c99, _] = percentiles(&mut self.window_compute);
            let [_, l99, _] = percentiles(&mut self.window_late);
            tracing::info!(
                ticks = self.stats.ticks,
                overruns = self.stats.overruns,
                skipped = self.stats.skipped,
                compute_p50_us = c50,
                compute_p99_us = c99,
                lateness_p99_us = l99,
                ring_drops = self.ring.drops(),
                event_drops = self.stats.event_drops,
                samples = core.samples,
                windows_scored = core.windows_scored,
                lagged_windows = core.lagged_windows,
                breaks = core.breaks,
                state = %out.state,
                "Scorer summary"
            );
            self.window_compute.clear();
            self.window_late.clear();
        }
    }
}

/// The flight clock: an absolute schedule (tick k is due at start + k periods, no drift);
/// ticks whose time has passed entirely are counted as skipped, never run in a burst.
fn wall_loop(
    model: Arc<Model>,
    cfg: &crate::config::ScorerConfig,
    proba: bool,
    ring: &Ring<Handoff>,
    tx: &Sender<Event>,
    shutdown: &Shutdown,
) -> ScorerStats {
    let period = Duration::from_secs_f64(model.tick_period_s);
    let mut core = ScorerCore::new(model, cfg.max_age_s);
    let mut book = Book::new(period, cfg.summary_interval_s, proba, tx, ring);
    let period_ns = period.as_nanos().max(1) as u64;
    let start = Instant::now();
    let mut k: u64 = 1;
    let mut last_push: Option<Instant> = None;
    let prewarm = Duration::from_secs_f64(cfg.prewarm_us * 1e-6);
    while !shutdown.is_triggered() {
        let due = start + Duration::from_nanos(period_ns.saturating_mul(k));
        if !prewarm.is_zero() {
            let warm_at = due.checked_sub(prewarm).unwrap_or(due);
            let now = Instant::now();
            if warm_at > now {
                std::thread::sleep(warm_at - now);
                // Re-score until the next pass would run past the due time. One pass brings
                // the data back after the sleep, but the tick only runs at full speed after
                // a few (examples in the README's bench section).
                let mut pass = Duration::ZERO;
                loop {
                    let t = Instant::now();
                    if t + pass >= due {
                        break;
                    }
                    core.prewarm();
                    pass = t.elapsed();
                }
                // Spin the rest of the way: a sleep this short lets the core idle and lose
                // what the prewarm brought in.
                while Instant::now() < due {
                    std::hint::spin_loop();
                }
            }
        }
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let woke = Instant::now();
        let late = woke.saturating_duration_since(due);
        let behind = (late.as_secs_f64() / period.as_secs_f64()).floor() as u64;
        if behind > 0 {
            book.stats.skipped += behind;
            k += behind;
        }
        k += 1;
        let t0 = Instant::now();
        while let Some(h) = ring.pop() {
            core.push(h.t, &h.sample, h.continuity);
            last_push = Some(t0);
        }
        // Telemetry time now: the newest sample's time plus the wall time since it arrived.
        let now_t = match (core.last_heard_t(), last_push) {
            (Some(t), Some(p)) => t + t0.duration_since(p).as_secs_f64(),
            _ => 0.0,
        };
        let out = core.tick(now_t);
        let compute = t0.elapsed();
        book.tick(&core, &out, compute, late);
    }
    book.stats
}

/// The telemetry clock: ticks fall on telemetry time (see [`TelemetryClock`]); ingest blocks
/// instead of dropping, so every sample is scored whatever the replay speed.
fn telemetry_loop(
    model: Arc<Model>,
    cfg: &crate::config::ScorerConfig,
    proba: bool,
    ring: &Ring<Handoff>,
    tx: &Sender<Event>,
    shutdown: &Shutdown,
) -> ScorerStats {
    let period = Duration::from_secs_f64(model.tick_period_s);
    let mut clock = TelemetryClock::new(model.tick_period_s);
    let mut core = ScorerCore::new(model, cfg.max_age_s);
    let mut book = Book::new(period, cfg.summary_interval_s, proba, tx, ring);
    loop {
        let Some(h) = ring.pop() else {
            // Drain what ingest handed over before stopping.
            if shutdown.is_triggered() {
                break;
            }
            std::thread::sleep(Duration::from_micros(500));
            continue;
        };
        // Every tick goes to the book as it runs (the clock lends the core for it), so none is
        // lost however many one sample brings (a silence brings up to max_age_s of them).
        let mut since = Instant::now();
        let before = clock.skipped;
        clock.push(&mut core, h.t, &h.sample, h.continuity, |_, o, core| {
            book.tick(core, o, since.elapsed(), Duration::ZERO);
            since = Instant::now();
        });
        book.stats.skipped += clock.skipped - before;
    }
    book.stats
}

fn damage_frame(d: &Detection, framer: &mut Framer) -> Vec<u8> {
    framer.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &alert::damage_text(d))
}

/// Where the alert thread's output goes: the durable log, the link, and the frame builder.
struct AlertOut {
    log: AlertLog,
    link: LinkTx,
    framer: Framer,
}

fn alert_loop(
    out: AlertOut,
    cfg: &crate::config::AlertConfig,
    autopilot: u8,
    request_rate_hz: f64,
    rx: &Receiver<Event>,
    shutdown: &Shutdown,
) -> AlertStats {
    let AlertOut {
        mut log,
        link,
        mut framer,
    } = out;
    let mut stats = AlertStats::default();
    let mut latched: Option<(Detection, Instant)> = None;
    let mut last_heartbeat = Instant::now() - Duration::from_secs(2);
    let mut last_request: Option<Instant> = None;
    let mut state = MonitorState::WarmingUp;
    let started = Instant::now();
    let mut buf = Vec::with_capacity(512);
    loop {
        let ev = rx.recv_timeout(Duration::from_millis(50));
        match ev {
            Ok(Event::Damage(d)) => {
                let text = alert::damage_text(&d);
                let rec = AlertRecord {
                    time_unix_s: unix_now(),
                    kind: "damage",
                    state: MonitorState::Alert.name(),
                    class: Some(d.class.name()),
                    probability: Some(d.probability),
                    telemetry_t_s: Some(d.telemetry_t_s),
                    text,
                };
                // Durable first: the alert counts as sent once it is on disk.
                if let Err(e) = log.append(&rec) {
                    stats.log_errors += 1;
                    tracing::error!(error = %e, path = %log.path().display(), "Cannot write the alert log");
                }
                tracing::error!(
                    class = d.class.name(),
                    p = d.probability,
                    t = d.telemetry_t_s,
                    "DAMAGE detected"
                );
                link.send(&damage_frame(&d, &mut framer));
                stats.statustext_sent += 1;
                stats.damage_alerts += 1;
                latched = Some((d, Instant::now()));
            }
            Ok(Event::State(s)) => {
                state = s;
                if s != MonitorState::Alert {
                    let text = alert::state_text(s);
                    let rec = AlertRecord {
                        time_unix_s: unix_now(),
                        kind: "state",
                        state: s.name(),
                        class: None,
                        probability: None,
                        telemetry_t_s: None,
                        text: text.clone(),
                    };
                    if log.append(&rec).is_err() {
                        stats.log_errors += 1;
                    }
                    tracing::info!(state = %s, "Monitor state changed");
                    link.send(&framer.statustext(alert::state_severity(s), &text));
                    stats.statustext_sent += 1;
                }
                if s == MonitorState::WarmingUp {
                    latched = None;
                }
            }
            Ok(Event::Proba(t, p)) => {
                buf.clear();
                let ms = (t * 1000.0).round().clamp(0.0, u32::MAX as f64) as u32;
                framer.probabilities(&p, ms, &mut buf);
                link.send(&buf);
            }
            Err(crossbeam::channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam::channel::RecvTimeoutError::Disconnected) => break,
        }
        // Rate-limited repeat of the latched alert.
        if let Some((d, at)) = &mut latched
            && at.elapsed().as_secs_f64() >= cfg.repeat_interval_s
        {
            *at = Instant::now();
            link.send(&damage_frame(d, &mut framer));
            stats.statustext_sent += 1;
        }
        if last_heartbeat.elapsed() >= Duration::from_secs(1) {
            last_heartbeat = Instant::now();
            link.send(&framer.heartbeat(state));
        }
        // Ask for the message rates once the link is up, and again every minute (the
        // autopilot may have rebooted).
        if request_rate_hz > 0.0
            && started.elapsed() >= Duration::from_secs(1)
            && last_request.is_none_or(|t| t.elapsed() >= Duration::from_secs(60))
        {
            buf.clear();
            framer.message_intervals(autopilot, request_rate_hz, &mut buf);
            if link.send(&buf) > 0 {
                last_request = Some(Instant::now());
                tracing::info!(
                    rate_hz = request_rate_hz,
                    "Asked the autopilot for its telemetry rates"
                );
            }
        }
        if shutdown.is_triggered() && rx.is_empty() {
            break;
        }
    }
    stats
}

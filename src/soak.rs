//! Soak: the daemon on real loopback sockets for a long stretch, fed back-to-back simulated
//! flights (every class, random design points, damage at a random time in longer flights,
//! optional turbulence and sensor noise) while a thread burns the other core; then hours of
//! nominal flight scored on the telemetry clock. The flights are the paper's open-loop turn or
//! ([`SoakScenario::ClosedLoop`]) the autopilot flying each flight's seeded mission, received
//! as a companion computer receives it. The report says what was detected, missed,
//! misclassified and falsely alarmed, how the tick held its deadline, whether anything was
//! dropped, and whether memory grew.
//!
//! Ground truth: the generator notes the wall-clock span of each flight; every line of the
//! daemon's own alert log (the durable record of what was sent to the pilot) is matched to the
//! flight it falls in, and its telemetry time to that flight's onset.

use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::alert::AlertRecord;
use crate::companion::{self, Link};
use crate::config::{Config, SigningKeyError};
use crate::daemon::{Daemon, DaemonError};
use crate::ingest::{Counters, split_frames};
use crate::model::Model;
use crate::replay::{Rates, autopilot_frames, group_by_time, score_frames, send_frames};
use crate::shutdown::Shutdown;
use crate::sim::{self, DamageCase, DesignPoint, FlightSpec, Intensity};
use crate::stats::{Spread, percentiles};

/// What the soak flies.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum SoakScenario {
    /// The paper's open-loop 45-degree turn, every message at the simulator's 200 Hz. Its
    /// nominal hours fly in still air without noise.
    #[default]
    Paper,
    /// The autopilot flying each flight's seeded mission
    /// ([`FlightSpec::closed_loop`], what `sim --scenario closed-loop --seed` flies), received
    /// as a companion computer receives it ([`companion::frames_with_servos`]: every message
    /// at `attitude_hz` with jitter, SERVO_OUTPUT_RAW beside them). Its nominal hours fly in
    /// the soak's turbulence and noise.
    ClosedLoop {
        /// ATTITUDE's rate (and every other message's), Hz.
        attitude_hz: f64,
        /// AOA_SSA's rate, Hz (0: not sent, so that the daemon derives the air data).
        air_data_hz: f64,
        /// Whose message set the stream is (PX4's has no AOA_SSA).
        autopilot: crate::replay::Autopilot,
    },
}

/// What to soak.
#[derive(Debug, Clone)]
pub struct SoakConfig {
    /// The flights.
    pub scenario: SoakScenario,
    /// Wall-clock seconds of live flights.
    pub duration_s: f64,
    /// Master seed: the same seed flies the same flights.
    pub seed: u64,
    /// Turbulence in the live flights.
    pub turbulence: Intensity,
    /// Sensor noise in the live flights.
    pub sensor_noise: bool,
    /// Sensor noise as a multiple of the GTM 1-sigma values (with `sensor_noise`).
    pub noise_scale: f64,
    /// Run a thread that burns a core meanwhile.
    pub burn_cpu: bool,
    /// Length of each live flight, s (drawn uniformly in this range). The paper's open-loop
    /// turn drifts after about 25 s, so its flights stay within the 25 s the anytime model was
    /// trained on (see docs/validation.md); closed-loop flights may be longer.
    pub flight_s: (f64, f64),
    /// Hours of nominal flight scored afterwards on the telemetry clock (0: none).
    pub nominal_hours: f64,
    /// Length of each nominal flight, s.
    pub nominal_flight_s: f64,
    /// The daemon's alert log (created fresh).
    pub alert_file: PathBuf,
    /// The model's file, for the commands that fly a false alarm again (`None`: embedded).
    pub model_path: Option<PathBuf>,
    /// The rule the model's own was replaced with, for the same commands (`None`: its own).
    pub rule: Option<crate::model::rule::Rule>,
}

impl Default for SoakConfig {
    fn default() -> Self {
        SoakConfig {
            scenario: SoakScenario::Paper,
            duration_s: 600.0,
            seed: 1,
            turbulence: Intensity::None,
            sensor_noise: false,
            noise_scale: 1.0,
            burn_cpu: true,
            flight_s: (15.0, 25.0),
            nominal_hours: 10.0,
            nominal_flight_s: 25.0,
            alert_file: std::env::temp_dir()
                .join(format!("damage-monitor-soak-{}.jsonl", std::process::id())),
            model_path: None,
            rule: None,
        }
    }
}

impl SoakConfig {
    /// A closed-loop soak at `attitude_hz`: live flights of 30-120 s with the damage 10 s or
    /// more into the mission and 5 s or more before its end, nominal flights of 120 s (the
    /// lengths of the closed-loop test sets).
    pub fn closed_loop(attitude_hz: f64) -> SoakConfig {
        SoakConfig::closed_loop_from(
            attitude_hz,
            attitude_hz,
            crate::replay::Autopilot::ArduPilot,
        )
    }

    /// [`SoakConfig::closed_loop`] with AOA_SSA at `air_data_hz` (0: not sent) and
    /// `autopilot`'s message set (PX4's sends no AOA_SSA).
    pub fn closed_loop_from(
        attitude_hz: f64,
        air_data_hz: f64,
        autopilot: crate::replay::Autopilot,
    ) -> SoakConfig {
        let air_data_hz = match autopilot {
            crate::replay::Autopilot::ArduPilot => air_data_hz,
            crate::replay::Autopilot::Px4 => 0.0,
        };
        SoakConfig {
            scenario: SoakScenario::ClosedLoop {
                attitude_hz,
                air_data_hz,
                autopilot,
            },
            flight_s: (30.0, 120.0),
            nominal_flight_s: 120.0,
            ..SoakConfig::default()
        }
    }

    /// The frames the soak sends for a flight simulated from `spec` whose seed is `seed`.
    fn frames(&self, spec: &FlightSpec, seed: u64) -> Result<Vec<(f64, Vec<u8>)>, String> {
        let run = sim::simulate(spec).map_err(|e| e.to_string())?;
        match self.scenario {
            SoakScenario::Paper => autopilot_frames(&run.flight, &Rates::default(), 1, 0.0),
            SoakScenario::ClosedLoop {
                attitude_hz,
                air_data_hz,
                autopilot,
            } => {
                let mut link = Link::with_rates(attitude_hz, None, None, Some(air_data_hz));
                link.autopilot = autopilot;
                companion::frames_with_servos(&run, &link, seed).map_err(|e| e.to_string())
            }
        }
    }

    /// The nominal flight number `i` of the nominal hours, and its design seed.
    fn nominal_flight(&self, i: u64) -> Result<(FlightSpec, u64), String> {
        let design_seed = derive(self.seed, 6, i);
        let d = self.nominal_flight_s;
        let spec = match self.scenario {
            SoakScenario::Paper => FlightSpec {
                duration_s: d,
                onset_s: d,
                noise_seed: derive(self.seed, 5, i),
                ..FlightSpec::paper(DesignPoint::from_seed(design_seed), DamageCase::Nominal)
            },
            SoakScenario::ClosedLoop { .. } => FlightSpec {
                turbulence: self.turbulence,
                sensor_noise: self.sensor_noise,
                noise_scale: self.noise_scale,
                ..FlightSpec::closed_loop(design_seed, DamageCase::Nominal, d, d)
                    .map_err(|e| e.to_string())?
            },
        };
        Ok((spec, design_seed))
    }

    /// The commands that fly nominal flight `design_seed` again and score it.
    fn reproduce(&self, design_seed: u64) -> String {
        let d = self.nominal_flight_s;
        let flight = match self.scenario {
            SoakScenario::Paper => {
                format!("--damage nominal --seed {design_seed} --duration-s {d} --onset-s {d}")
            }
            SoakScenario::ClosedLoop {
                attitude_hz,
                air_data_hz,
                autopilot,
            } => {
                let mut f = format!(
                    "--scenario closed-loop --damage nominal --seed {design_seed} --duration-s {d} --onset-s {d} --attitude-hz {attitude_hz}"
                );
                match autopilot {
                    crate::replay::Autopilot::Px4 => f += " --autopilot px4",
                    crate::replay::Autopilot::ArduPilot if air_data_hz != attitude_hz => {
                        f += &format!(" --air-data-hz {air_data_hz}");
                    }
                    crate::replay::Autopilot::ArduPilot => {}
                }
                if self.turbulence != sim::Intensity::None {
                    f += &format!(" --turbulence {}", self.turbulence.name());
                }
                if self.sensor_noise {
                    f += &format!(" --noise-scale {}", self.noise_scale);
                }
                f
            }
        };
        format!(
            "damage-monitor sim {flight} --tlog F.tlog && damage-monitor score F.tlog{}{}",
            self.model_path
                .as_ref()
                .map(|p| format!(" --model {}", p.display()))
                .unwrap_or_default(),
            self.rule
                .map(|r| format!(" --rule {}", r.spec()))
                .unwrap_or_default()
        )
    }
}

/// Resident memory at the start (daemon running, first flight generated) and at the end, KiB.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Rss {
    /// At the start.
    pub start: u64,
    /// At the end.
    pub end: u64,
}

/// The nominal hours scored on the telemetry clock.
#[derive(Debug, Clone, Default, Serialize)]
pub struct NominalHours {
    /// Flights.
    pub flights: usize,
    /// Hours of telemetry scored (excluding each flight's first window, warming up).
    pub monitored_hours: f64,
    /// Alerts raised (all false).
    pub false_alarms: u64,
    /// Each of them, so that it can be flown again (`damage-monitor sim`) and scored.
    pub alarms: Vec<NominalFalseAlarm>,
    /// Flights that could not be flown or scored (each named in `errors`).
    pub failed_flights: usize,
    /// Why, one line per failed flight.
    pub errors: Vec<String>,
    /// False alarms per monitored flight hour.
    pub false_alarms_per_flight_hour: f64,
    /// Ticks scored.
    pub ticks: u64,
    /// Windows scored.
    pub windows_scored: u64,
    /// Of them, those beyond the model's envelope (SPE, T^2 or the implied weight): nominal
    /// flights like the model's training should have almost none.
    pub outside_windows: u64,
    /// Of those, the ones whose implied weight was outside the model's weight check.
    pub weight_outside_windows: u64,
    /// Flights that went OUT_OF_ENVELOPE at least once.
    pub out_of_envelope_flights: usize,
    /// Wall-clock seconds it took.
    pub wall_s: f64,
}

/// A false alarm in the nominal hours.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NominalFalseAlarm {
    /// The flight's index in the nominal hours.
    pub flight: u64,
    /// Its design point's seed (`sim --seed`).
    pub design_seed: u64,
    /// The class alerted.
    pub class: DamageCase,
    /// Its probability.
    pub probability: f32,
    /// Telemetry time of the alert, s.
    pub telemetry_t_s: f64,
    /// The commands that fly the flight again and score it.
    pub reproduce: String,
}

/// One live flight and what the monitor made of it.
#[derive(Debug, Clone, Serialize)]
pub struct FlightOutcome {
    /// The class flown.
    pub class: &'static str,
    /// Design-point seed.
    pub design_seed: u64,
    /// Length, s.
    pub duration_s: f64,
    /// Damage onset, s into the flight (damaged flights).
    pub onset_s: Option<f64>,
    /// Alerts raised during the flight: class and telemetry time.
    pub alerts: Vec<(String, f64)>,
    /// Detection delay after onset, s, when the right class was alerted after onset.
    pub detection_s: Option<f64>,
}

/// The soak report.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SoakReport {
    /// UTC date of the run (YYYY-MM-DD).
    pub date_utc: String,
    /// What was flown.
    pub scenario: SoakScenario,
    /// The models the daemon chose among, in order (files, or `embedded ...`): the one it
    /// scored with is `model_in_use`.
    pub model: String,
    /// The model the daemon scored with at the end, by its index in `model`.
    pub model_in_use: usize,
    /// Times the daemon changed models (the live flights are one stream: 0 expected).
    pub model_switches: u64,
    /// Wall-clock seconds of live flights.
    pub duration_s: f64,
    /// Flights flown live.
    pub flights: usize,
    /// Damaged flights.
    pub damage_events: usize,
    /// Damage alerted with the right class after onset.
    pub detected: usize,
    /// Damaged flights with no alert.
    pub missed: usize,
    /// Damaged flights whose first alert named another class.
    pub misclassified: usize,
    /// Alerts in nominal flights or before the onset.
    pub false_alarms: usize,
    /// Detection delay after onset, s.
    pub detection_s: Spread,
    /// Detection rate the model card promises (its test set), for comparison.
    pub card_detection_rate: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks over their deadline.
    pub overruns: u64,
    /// Ticks skipped.
    pub skipped_ticks: u64,
    /// Ticks that scored two windows (catching up on late telemetry).
    pub catch_up_ticks: u64,
    /// Windows dropped unscored (the scorer more than 8 periods behind the telemetry, or the
    /// telemetry stale while they waited).
    pub lagged_windows: u64,
    /// Tick compute time, us.
    pub tick_compute_us: Spread,
    /// Compute of the ticks that scored exactly one window, us.
    pub tick_compute_one_window_us: Spread,
    /// Tick lateness, us.
    pub tick_lateness_us: Spread,
    /// Datagrams the generator sent.
    pub datagrams_sent: u64,
    /// Datagrams the daemon received.
    pub datagrams_received: u64,
    /// STATUSTEXT damage alerts the generator (as the autopilot) received back.
    pub statustext_damage_received: u64,
    /// Samples dropped by the ring.
    pub ring_drops: u64,
    /// Rejected input (should be none: the generator sends clean telemetry).
    pub rejected: u64,
    /// Resident memory, KiB.
    pub rss_kib: Rss,
    /// Hours of nominal flight on the telemetry clock.
    pub nominal: NominalHours,
    /// Every live flight.
    pub flight_log: Vec<FlightOutcome>,
    /// Where the run falls short of the soak's bounds (empty: passed).
    pub failures: Vec<String>,
}

/// Why a soak could not run.
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    /// The daemon did not start.
    #[error(transparent)]
    Daemon(#[from] DaemonError),
    /// The configuration's signing key cannot be used.
    #[error(transparent)]
    SigningKey(#[from] SigningKeyError),
    /// A socket or file problem.
    #[error("{what}: {source}")]
    Io {
        /// What was done.
        what: String,
        /// The error.
        source: std::io::Error,
    },
}

fn io(what: &str) -> impl Fn(std::io::Error) -> SoakError + '_ {
    move |source| SoakError::Io {
        what: what.into(),
        source,
    }
}

/// Resident set size of this process, KiB (Linux; 0 elsewhere).
pub fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

/// A seed derived from the master seed, a stream and an index (SplitMix64 mixing).
fn derive(seed: u64, stream: u64, i: u64) -> u64 {
    let mut z = seed
        .wrapping_add(stream.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(i.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The live flight number `i`: every block of six flights flies each class once, in a random
/// order. Its seed is `derive(cfg.seed, 4, i)` (closed loop: the seed of the design, the
/// mission, the noise and the link).
///
/// # Errors
/// [`sim::SimError`] if a closed-loop flight's design point does not trim.
pub fn live_flight(cfg: &SoakConfig, i: u64) -> Result<FlightSpec, sim::SimError> {
    let block = i / 6;
    let mut order = DamageCase::ALL;
    let mut rng = ChaCha8Rng::seed_from_u64(derive(cfg.seed, 1, block));
    for k in (1..order.len()).rev() {
        order.swap(k, rng.random_range(0..=k));
    }
    let class = order[(i % 6) as usize];
    let mut rng = ChaCha8Rng::seed_from_u64(derive(cfg.seed, 2, i));
    let (lo, hi) = cfg.flight_s;
    let duration_s = if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    };
    let seed = derive(cfg.seed, 4, i);
    Ok(match cfg.scenario {
        SoakScenario::Paper => {
            let onset_s = rng.random_range(6.0..(duration_s - 3.0).max(6.5));
            FlightSpec {
                onset_s: (onset_s * 200.0).round() / 200.0,
                duration_s,
                turbulence: cfg.turbulence,
                sensor_noise: cfg.sensor_noise,
                noise_scale: cfg.noise_scale,
                noise_seed: derive(cfg.seed, 3, i),
                ..FlightSpec::paper(DesignPoint::from_seed(seed), class)
            }
        }
        SoakScenario::ClosedLoop { .. } => {
            let onset_s = rng.random_range(10.0..(duration_s - 5.0).max(10.5));
            FlightSpec {
                turbulence: cfg.turbulence,
                sensor_noise: cfg.sensor_noise,
                noise_scale: cfg.noise_scale,
                ..FlightSpec::closed_loop(
                    seed,
                    class,
                    duration_s,
                    (onset_s * 200.0).round() / 200.0,
                )?
            }
        }
    })
}

/// Run the soak: live flights through the daemon (on `config`, whose link is replaced by an
/// ephemeral loopback port and whose alert log by `cfg.alert_file`), then the nominal hours.
/// The daemon chooses among `models` as it does in flight ([`Daemon::start_choosing`]; one
/// model: that one); the card's detection rate and the nominal hours are the chosen model's
/// ([`SoakReport::model_in_use`]). `progress` is called after each live flight with (flights,
/// elapsed s).
///
/// # Errors
/// [`SoakError`] if the daemon or the sockets cannot be set up.
///
/// # Panics
/// If `models` is empty.
pub fn run(
    cfg: &SoakConfig,
    config: &Config,
    models: Vec<Arc<Model>>,
    shutdown: &Shutdown,
    mut progress: impl FnMut(usize, f64),
) -> Result<SoakReport, SoakError> {
    assert!(!models.is_empty(), "a soak needs a model");
    let mut config = config.clone();
    config.ingest.listen = "udpin:127.0.0.1:0".into();
    config.alerts.file = cfg.alert_file.clone();
    let _ = std::fs::remove_file(&cfg.alert_file);
    let daemon = Daemon::start_choosing(&config, models.clone())?;
    let to: SocketAddr = daemon.local_addr();
    let socket = UdpSocket::bind("127.0.0.1:0").map_err(io("generator socket"))?;
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .map_err(io("generator socket"))?;
    let stop = Arc::new(AtomicBool::new(false));

    // The autopilot side: count the damage alerts the daemon sends back.
    let received = Arc::new(AtomicU64::new(0));
    let listener = {
        let (s, stop, received) = (
            socket.try_clone().map_err(io("generator socket"))?,
            stop.clone(),
            received.clone(),
        );
        let sys = config.alerts.system_id;
        std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !stop.load(Ordering::Relaxed) {
                if let Ok((n, _)) = s.recv_from(&mut buf) {
                    let mut c = Counters::default();
                    split_frames(&buf[..n], false, sys, &mut c, |_, _, m| {
                        if let mavlink::dialects::ardupilotmega::MavMessage::STATUSTEXT(t) = m
                            && t.text.starts_with(b"DAMAGE")
                        {
                            received.fetch_add(1, Ordering::Relaxed);
                        }
                    });
                }
            }
        })
    };
    let burner = cfg.burn_cpu.then(|| {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut x = 0x1234_5678_u64;
            while !stop.load(Ordering::Relaxed) {
                for _ in 0..100_000 {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            }
        })
    });

    let started = Instant::now();
    let mut spans: Vec<(f64, f64, FlightSpec, u64)> = Vec::new();
    let mut sent = 0u64;
    let mut rss_start = 0;
    let never = Shutdown::new();
    let mut i = 0u64;
    while started.elapsed().as_secs_f64() < cfg.duration_s && !shutdown.is_triggered() {
        let design_seed = derive(cfg.seed, 4, i);
        let spec = live_flight(cfg, i);
        i += 1;
        // A design point that does not trim or a flight that cannot be flown is passed over.
        let Ok(spec) = spec else {
            continue;
        };
        let Ok(frames) = cfg.frames(&spec, design_seed) else {
            continue;
        };
        // One datagram per instant: what the autopilot sends at that time.
        let frames = group_by_time(&frames);
        if rss_start == 0 {
            rss_start = rss_kib();
        }
        let t0 = crate::tlog::now_us() as f64 * 1e-6;
        sent += send_frames(&socket, to, &frames, 1.0, &never).map_err(io("sending telemetry"))?;
        spans.push((t0, crate::tlog::now_us() as f64 * 1e-6, spec, design_seed));
        progress(spans.len(), started.elapsed().as_secs_f64());
    }
    // Let the last alerts through, then stop everything.
    std::thread::sleep(Duration::from_millis(500));
    let rss_end = rss_kib();
    let report = daemon.stop();
    stop.store(true, Ordering::Relaxed);
    let _ = listener.join();
    if let Some(b) = burner {
        let _ = b.join();
    }
    let duration_s = started.elapsed().as_secs_f64();

    // Match every damage line of the alert log to its flight.
    let log = std::fs::read_to_string(&cfg.alert_file).map_err(io("reading the alert log"))?;
    let mut outcomes: Vec<FlightOutcome> = spans
        .iter()
        .map(|(_, _, s, seed)| FlightOutcome {
            class: s.damage.name(),
            design_seed: *seed,
            duration_s: s.duration_s,
            onset_s: (s.damage != DamageCase::Nominal).then_some(s.onset_s),
            alerts: Vec::new(),
            detection_s: None,
        })
        .collect();
    let mut unmatched = 0usize;
    for rec in crate::alert::read_log(&log).flatten() {
        let AlertRecord::Damage {
            time_unix_s: at,
            class,
            telemetry_t_s: t,
            ..
        } = rec
        else {
            continue;
        };
        let k = spans.iter().rposition(|(t0, _, _, _)| *t0 <= at);
        match k {
            Some(k) => outcomes[k].alerts.push((class.name().to_string(), t)),
            None => unmatched += 1,
        }
    }
    let model = models[report.model_in_use.min(models.len() - 1)].clone();
    let mut r = SoakReport {
        date_utc: utc_date(),
        scenario: cfg.scenario,
        duration_s,
        flights: outcomes.len(),
        model_in_use: report.model_in_use,
        model_switches: report.model_switches,
        card_detection_rate: crate::model::card_detection_rate(&model),
        false_alarms: unmatched,
        ..SoakReport::default()
    };
    let mut delays = Vec::new();
    for o in &mut outcomes {
        match o.onset_s {
            None => r.false_alarms += o.alerts.len(),
            Some(onset) => {
                r.damage_events += 1;
                let before = o.alerts.iter().filter(|(_, t)| *t < onset).count();
                r.false_alarms += before;
                match o.alerts.iter().find(|(_, t)| *t >= onset) {
                    None => r.missed += 1,
                    Some((c, t)) if c == o.class => {
                        r.detected += 1;
                        o.detection_s = Some(t - onset);
                        delays.push(t - onset);
                    }
                    Some(_) => r.misclassified += 1,
                }
            }
        }
    }
    r.detection_s = percentiles(&mut delays);
    r.flight_log = outcomes;
    r.ticks = report.ticks;
    r.overruns = report.overruns;
    r.skipped_ticks = report.skipped_ticks;
    r.catch_up_ticks = report.catch_up_ticks;
    r.lagged_windows = report.lagged_windows;
    r.tick_compute_us = report.tick_compute_us;
    r.tick_compute_one_window_us = report.tick_compute_one_window_us;
    r.tick_lateness_us = report.tick_lateness_us;
    r.datagrams_sent = sent;
    r.datagrams_received = report.ingest.datagrams;
    r.statustext_damage_received = received.load(Ordering::Relaxed);
    r.ring_drops = report.ring_drops;
    r.rejected = report.ingest.total_rejected();
    r.rss_kib = Rss {
        start: rss_start,
        end: rss_end,
    };
    if cfg.nominal_hours > 0.0 && !shutdown.is_triggered() {
        r.nominal = nominal_hours(cfg, &config, model)?;
    }
    r.failures = r.failures();
    Ok(r)
}

/// Score `cfg.nominal_hours` of nominal flights through the daemon's pipeline on the
/// telemetry clock (all cores).
///
/// # Errors
/// [`SigningKeyError`] if the configuration requires signing with a key that cannot be used.
pub fn nominal_hours(
    cfg: &SoakConfig,
    config: &Config,
    model: Arc<Model>,
) -> Result<NominalHours, SigningKeyError> {
    config.pipeline(&model)?;
    let t = Instant::now();
    // Enough flights for the monitored hours (each flight's first window only warms up).
    let monitored_per_flight = (cfg.nominal_flight_s - model.window_s).max(1.0);
    let n = ((cfg.nominal_hours * 3600.0) / monitored_per_flight).ceil() as u64;
    // Per flight: monitored seconds, its false alarms, ticks, its envelope counts (windows
    // scored, outside, outside by weight, entries); or why it could not be flown.
    type Scored = Result<(f64, Vec<NominalFalseAlarm>, u64, [u64; 4]), String>;
    let per: Vec<Scored> = (0..n)
        .into_par_iter()
        .map(|i| {
            let fail = |e: String| format!("nominal flight {i}: {e}");
            let (spec, design_seed) = cfg.nominal_flight(i).map_err(fail)?;
            let fail = |e: String| format!("nominal flight {i} (design seed {design_seed}): {e}");
            let frames = cfg.frames(&spec, design_seed).map_err(fail)?;
            let rep = score_frames(frames.iter().map(|f| f.1.as_slice()), model.clone(), config)
                .map_err(|e| fail(e.to_string()))?;
            let monitored = (rep.telemetry_s - model.window_s).max(0.0);
            let alarms = rep
                .alerts
                .iter()
                .map(|a| NominalFalseAlarm {
                    flight: i,
                    design_seed,
                    class: a.class,
                    probability: a.probability,
                    telemetry_t_s: a.telemetry_t_s,
                    reproduce: cfg.reproduce(design_seed),
                })
                .collect();
            let envelope = [
                rep.windows_scored,
                rep.outside_windows,
                rep.weight_outside_windows,
                rep.out_of_envelope_entries,
            ];
            Ok((monitored, alarms, rep.ticks, envelope))
        })
        .collect();
    let errors: Vec<String> = per
        .iter()
        .filter_map(|p| p.as_ref().err().cloned())
        .collect();
    let per: Vec<_> = per.into_iter().filter_map(Result::ok).collect();
    let monitored_hours = per.iter().map(|p| p.0).sum::<f64>() / 3600.0;
    let alarms: Vec<NominalFalseAlarm> = per.iter().flat_map(|p| p.1.iter().cloned()).collect();
    let false_alarms = alarms.len() as u64;
    Ok(NominalHours {
        flights: per.len(),
        monitored_hours,
        false_alarms,
        alarms,
        failed_flights: errors.len(),
        errors,
        false_alarms_per_flight_hour: if monitored_hours > 0.0 {
            false_alarms as f64 / monitored_hours
        } else {
            f64::NAN
        },
        ticks: per.iter().map(|p| p.2).sum(),
        windows_scored: per.iter().map(|p| p.3[0]).sum(),
        outside_windows: per.iter().map(|p| p.3[1]).sum(),
        weight_outside_windows: per.iter().map(|p| p.3[2]).sum(),
        out_of_envelope_flights: per.iter().filter(|p| p.3[3] > 0).count(),
        wall_s: t.elapsed().as_secs_f64(),
    })
}

impl SoakReport {
    /// The soak's bounds: overruns at most 0.1 % of ticks, no ring drop, no datagram lost on
    /// loopback, resident memory growth at most 5 MiB, the detection rate at least the model
    /// card's, no missed or misclassified damage, no false alarm in the live flights or in the
    /// nominal hours, and every nominal flight flown and scored.
    pub fn failures(&self) -> Vec<String> {
        let mut f = Vec::new();
        if self.overruns as f64 > 0.001 * self.ticks as f64 {
            f.push(format!(
                "{} overruns in {} ticks (bound 0.1 %)",
                self.overruns, self.ticks
            ));
        }
        if self.ring_drops > 0 {
            f.push(format!("{} samples dropped by the ring", self.ring_drops));
        }
        if self.datagrams_received != self.datagrams_sent {
            f.push(format!(
                "{} datagrams sent, {} received",
                self.datagrams_sent, self.datagrams_received
            ));
        }
        let growth = self.rss_kib.end.saturating_sub(self.rss_kib.start);
        if growth > 5 * 1024 {
            f.push(format!("resident memory grew by {growth} KiB (bound 5120)"));
        }
        let rate = if self.damage_events > 0 {
            self.detected as f64 / self.damage_events as f64
        } else {
            1.0
        };
        if rate < self.card_detection_rate - 1e-12 {
            f.push(format!(
                "detection rate {rate:.4} below the model card's {:.4}",
                self.card_detection_rate
            ));
        }
        if self.missed + self.misclassified > 0 {
            f.push(format!(
                "{} missed and {} misclassified damage events",
                self.missed, self.misclassified
            ));
        }
        if self.false_alarms > 0 {
            f.push(format!(
                "{} false alarms in live flights",
                self.false_alarms
            ));
        }
        if self.damage_events == 0 {
            f.push("no damage event was flown (soak too short)".into());
        }
        if self.model_switches > 0 {
            f.push(format!(
                "the daemon changed models {} times on one kind of stream",
                self.model_switches
            ));
        }
        for a in &self.nominal.alarms {
            f.push(format!(
                "false alarm in the nominal hours: flight {} (design seed {}), {} p={:.2} at telemetry t={:.2} s; again: {}",
                a.flight, a.design_seed, a.class, a.probability, a.telemetry_t_s, a.reproduce
            ));
        }
        if self.nominal.failed_flights > 0 {
            f.push(format!(
                "{} nominal flights not flown or scored: {}",
                self.nominal.failed_flights,
                self.nominal.errors.join("; ")
            ));
        }
        f
    }
}

/// Today's UTC date, YYYY-MM-DD (civil-from-days, no time-zone database needed).
pub fn utc_date() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0) as i64;
    let z = secs.div_euclid(86_400) + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn live_flights_are_seeded_and_cover_every_class_each_block() {
        let cfg = SoakConfig::default();
        let a: Vec<_> = (0..12).map(|i| live_flight(&cfg, i).unwrap()).collect();
        let b: Vec<_> = (0..12).map(|i| live_flight(&cfg, i).unwrap()).collect();
        assert_eq!(a, b);
        for block in a.chunks(6) {
            let mut c: Vec<_> = block.iter().map(|s| s.damage.index()).collect();
            c.sort_unstable();
            assert_eq!(c, vec![0, 1, 2, 3, 4, 5]);
        }
        for s in &a {
            assert!(s.duration_s >= 15.0 && s.duration_s < 25.0);
            assert!(s.onset_s >= 6.0 && s.onset_s <= s.duration_s - 3.0 + 1e-9);
        }
        assert_eq!(utc_date().len(), 10);
    }

    #[test]
    fn closed_loop_flights_are_the_sim_commands_flights_with_the_soaks_realism() {
        let cfg = SoakConfig {
            turbulence: sim::Intensity::LIGHT,
            sensor_noise: true,
            ..SoakConfig::closed_loop(50.0)
        };
        let mut classes = Vec::new();
        for i in 0..6 {
            let s = live_flight(&cfg, i).unwrap();
            let seed = derive(cfg.seed, 4, i);
            let own = FlightSpec::closed_loop(seed, s.damage, s.duration_s, s.onset_s).unwrap();
            assert_eq!(s.mission, own.mission);
            assert_eq!((s.design, s.noise_seed), (own.design, seed));
            assert_eq!(s.turbulence, sim::Intensity::LIGHT);
            assert!(s.sensor_noise);
            assert!((30.0..120.0).contains(&s.duration_s));
            assert!(s.onset_s >= 10.0 && s.onset_s <= s.duration_s - 5.0 + 1e-9);
            classes.push(s.damage.index());
        }
        classes.sort_unstable();
        assert_eq!(classes, vec![0, 1, 2, 3, 4, 5]);
        let (n, seed) = cfg.nominal_flight(3).unwrap();
        assert_eq!(
            (n.damage, n.duration_s, n.onset_s),
            (DamageCase::Nominal, 120.0, 120.0)
        );
        assert_eq!(n.turbulence, sim::Intensity::LIGHT);
        let again = cfg.reproduce(seed);
        assert!(
            again.starts_with(&format!(
                "damage-monitor sim --scenario closed-loop --damage nominal --seed {seed} --duration-s 120 --onset-s 120 --attitude-hz 50 --turbulence light --noise-scale 1 --tlog F.tlog && damage-monitor score F.tlog"
            )),
            "{again}"
        );
        // Without AOA_SSA (the daemon derives the air data): none of its frames for the same
        // flight, and the commands that fly it again say so.
        use crate::replay::Autopilot;
        let aoa_ssa = |frames: &[(f64, Vec<u8>)]| {
            frames
                .iter()
                .filter(|(_, f)| f[0] == 0xfd && f[7..10] == [0x0c, 0x2b, 0x00])
                .count()
        };
        assert!(aoa_ssa(&cfg.frames(&n, seed).unwrap()) > 1000);
        for (air, autopilot, flag) in [
            (0.0, Autopilot::ArduPilot, " --air-data-hz 0 "),
            (50.0, Autopilot::Px4, " --autopilot px4 "),
        ] {
            let d = SoakConfig {
                turbulence: sim::Intensity::LIGHT,
                sensor_noise: true,
                ..SoakConfig::closed_loop_from(50.0, air, autopilot)
            };
            assert!(
                matches!(d.scenario, SoakScenario::ClosedLoop { air_data_hz, .. } if air_data_hz == 0.0)
            );
            let again = d.reproduce(seed);
            assert!(again.contains(flag), "{again}");
            let (m, _) = d.nominal_flight(3).unwrap();
            assert_eq!(m, n);
            assert_eq!(aoa_ssa(&d.frames(&m, seed).unwrap()), 0);
        }
    }
}

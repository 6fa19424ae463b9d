//! Experimental design and training windows (paper section 2): sets of simulated flights, one
//! seed per set, and the sliding windows stacked into the PCA matrix.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::companion::{self, Link};
use crate::features::{self, FeatureKind, FeatureSpec, ScaleFit};
use crate::scorer::window_end_index;
use crate::sim::{self, DamageCase, DesignPoint, FlightSpec, Intensity, SimError, latin_hypercube};
use crate::telemetry::{Channel, Flight, N_CHANNELS, N_KINEMATIC};

/// When damage strikes in a set's flights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Onset {
    /// Every flight at the same time, s (the paper: 5 s).
    Fixed(f64),
    /// Uniformly drawn per flight in [a, b] s, seeded.
    Range(f64, f64),
    /// Never: every flight of the set is nominal, whatever class its place in the set would
    /// give it (long nominal flights for a false-alarm count).
    Never,
}

/// One set of flights (training, validation or test).
#[derive(Debug, Clone, PartialEq)]
pub struct SetSpec {
    /// Seed of the set's Latin hypercube (and of its onsets and noise).
    pub seed: u64,
    /// Flights per class.
    pub flights_per_class: usize,
    /// Damage onset.
    pub onset: Onset,
    /// Flight length, s.
    pub duration_s: f64,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Turbulence.
    pub turbulence: Intensity,
    /// Sensor noise.
    pub sensor_noise: bool,
    /// Sensor noise as a multiple of the GTM 1-sigma values.
    pub noise_scale: f64,
    /// Closed loop: each flight's autopilot flies its own seeded mission
    /// ([`crate::sim::mission::Mission::generate`]) instead of the paper's open-loop turn.
    pub closed_loop: bool,
    /// The telemetry as a companion computer receives it: each flight simulated at 200 Hz, sent
    /// over this link and received through the daemon's ingest onto the `rate_hz` grid
    /// ([`crate::companion`]). `None`: the simulator's samples at `rate_hz`, as the paper.
    pub companion: Option<Link>,
    /// Realism drawn per flight instead of the set's fixed `turbulence` and `noise_scale`.
    pub mix: Option<Mix>,
    /// Every flight at this gross weight, lb, its moments of inertia scaled with it (the mass
    /// laid out as before): an aircraft outside the design's 39-65 lb. `None`: the design's.
    pub weight_lb: Option<f64>,
}

/// Realism drawn per flight, uniformly in each range given (seeded by the set); a range not
/// given keeps the set's own value.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Mix {
    /// MIL-F-8785C W20, kt (with rotary gusts; below 0.5 kt: still air).
    pub w20_kt: Option<(f64, f64)>,
    /// Sensor noise as a multiple of the GTM 1-sigma values (0: none).
    pub noise_scale: Option<(f64, f64)>,
    /// Companion link latency, ms (with a companion link).
    pub latency_ms: Option<(f64, f64)>,
    /// With `w20_kt`, the share of flights flown in still air (0: none beyond W20's own draws
    /// below 0.5 kt); the rest draw W20 uniformly in the range. Still air is where an autopilot
    /// moves the rudder least, so a set that counts false alarms needs its share of it.
    pub still_share: f64,
    /// With `w20_kt`, the share of flights flown at the top of the range, its roughest air
    /// (0: none beyond the uniform draws); a set that counts false alarms in the air it is
    /// made for needs more of its top than a uniform draw gives it.
    pub top_share: f64,
    /// Closed loop, with an onset range: the share of flights whose onset is drawn within the
    /// time their mission spends turning inside the range (uniformly there), the rest, and a
    /// flight whose mission does not turn within the range, as the set's onset says. A mission
    /// turns a sixth of its time, so a forest sees few windows of a damage that struck in a
    /// turn (0: none beyond that).
    pub turn_onset_share: f64,
}

/// The onset within the time `mission` spends turning in `[a, b]`, at the fraction `v` of that
/// time (on the integration grid, and short of each turn's end), or `None` if it does not turn
/// there.
fn onset_in_a_turn(mission: &sim::mission::Mission, a: f64, b: f64, v: f64) -> Option<f64> {
    let mut spans = Vec::new();
    let mut start: f64 = 0.0;
    for seg in &mission.segments {
        let (lo, hi) = (start.max(a), (start + seg.duration_s).min(b));
        // A span shorter than two integration steps has no grid time safely inside it.
        if seg.maneuver.kind() == "turn" && hi - lo >= 2.0 * sim::DT {
            spans.push((lo, hi));
        }
        start += seg.duration_s;
    }
    let total: f64 = spans.iter().map(|(lo, hi)| hi - lo).sum();
    let mut left = v * total;
    for (lo, hi) in spans {
        if left <= hi - lo {
            // On the grid, and inside the turn (its end belongs to the next segment).
            let t = ((lo + left) / sim::DT).round() * sim::DT;
            return Some(t.clamp(lo, hi - sim::DT));
        }
        left -= hi - lo;
    }
    None
}

impl Mix {
    /// Every problem with the ranges, one sentence each.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        let mut check = |name: &str, r: Option<(f64, f64)>, max: f64| {
            if let Some((a, b)) = r
                && !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b && b <= max)
            {
                out.push(format!(
                    "{name} range {a}:{b} must satisfy 0 <= A <= B <= {max}"
                ));
            }
        };
        check("W20 (kt)", self.w20_kt, sim::turbulence::W20_MAX_KT);
        check("noise scale", self.noise_scale, 5.0);
        check("latency (ms)", self.latency_ms, 500.0);
        if !(self.still_share.is_finite() && (0.0..1.0).contains(&self.still_share)) {
            out.push(format!(
                "still-air share {} must be at least 0 and below 1",
                self.still_share
            ));
        } else if self.still_share > 0.0 && self.w20_kt.is_none() {
            out.push("a still-air share needs a W20 range".into());
        }
        if !(self.top_share.is_finite() && (0.0..1.0).contains(&self.top_share)) {
            out.push(format!(
                "top-of-range share {} must be at least 0 and below 1",
                self.top_share
            ));
        } else if self.top_share > 0.0 && self.w20_kt.is_none() {
            out.push("a top-of-range share needs a W20 range".into());
        } else if self.still_share + self.top_share >= 1.0 {
            out.push(format!(
                "the still-air share {} and the top-of-range share {} must leave some flights to the range",
                self.still_share, self.top_share
            ));
        }
        if !(self.turn_onset_share.is_finite() && (0.0..=1.0).contains(&self.turn_onset_share)) {
            out.push(format!(
                "turn-onset share {} must be 0 to 1",
                self.turn_onset_share
            ));
        }
        out
    }
}

/// The realism of one flight of a set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Realism {
    /// Turbulence.
    pub turbulence: Intensity,
    /// Sensor noise.
    pub sensor_noise: bool,
    /// Sensor noise as a multiple of the GTM 1-sigma values (with `sensor_noise`).
    pub noise_scale: f64,
    /// The companion link, if any.
    pub companion: Option<Link>,
}

impl SetSpec {
    /// The paper's protocol: onset 5 s, 8 s flights, no turbulence or noise.
    pub fn paper(seed: u64, flights_per_class: usize, rate_hz: f64) -> SetSpec {
        SetSpec {
            seed,
            flights_per_class,
            onset: Onset::Fixed(5.0),
            duration_s: 8.0,
            rate_hz,
            turbulence: Intensity::None,
            sensor_noise: false,
            noise_scale: 1.0,
            closed_loop: false,
            companion: None,
            mix: None,
            weight_lb: None,
        }
    }

    /// The realism of each of the set's `n` flights: the set's own, or drawn from its
    /// [`Mix`] (a stream of its own, so a set without a mix draws exactly as before).
    pub fn realism(&self, n: usize) -> Vec<Realism> {
        let fixed = Realism {
            turbulence: self.turbulence,
            sensor_noise: self.sensor_noise,
            noise_scale: self.noise_scale,
            companion: self.companion,
        };
        let Some(m) = self.mix else {
            return vec![fixed; n];
        };
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x7265_616c_6973_6d21);
        (0..n)
            .map(|_| {
                // Three draws per flight whatever is mixed, so one range does not move the others.
                // W20's first: a still-air share takes the bottom of it, a top-of-range share
                // its top, and the rest spreads over the range (with no share, the plain
                // uniform draw).
                let (share, top) = (m.still_share, m.top_share);
                let x = rng.random::<f64>();
                let w20 = m.w20_kt.map(|(a, b)| {
                    if x < share {
                        0.0
                    } else if x >= 1.0 - top {
                        b
                    } else {
                        a + (b - a) * (x - share) / (1.0 - share - top)
                    }
                });
                let mut u = |r: Option<(f64, f64)>| {
                    let x = rng.random::<f64>();
                    r.map(|(a, b)| a + (b - a) * x)
                };
                let (noise, latency) = (u(m.noise_scale), u(m.latency_ms));
                let mut r = fixed;
                if let Some(w) = w20 {
                    r.turbulence = if w < 0.5 {
                        Intensity::None
                    } else {
                        Intensity::MilSpec((w * 10.0).round() as u16)
                    };
                }
                if let Some(x) = noise {
                    (r.sensor_noise, r.noise_scale) = (x > 0.0, x);
                }
                if let (Some(ms), Some(l)) = (latency, r.companion.as_mut()) {
                    l.latency_ms = ms;
                }
                r
            })
            .collect()
    }
}

/// A simulated flight with its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct LabeledFlight {
    /// True class.
    pub class: DamageCase,
    /// Damage onset as simulated (on the integration grid), s. Nominal flights carry the onset
    /// drawn for them too; it marks where the rule's search ends.
    pub onset_s: f64,
    /// The design point.
    pub design: DesignPoint,
    /// The telemetry.
    pub flight: Flight,
    /// Closed loop, what the mission was flying when the damage struck (or, nominal, at the
    /// onset drawn for it): [`crate::sim::mission::Maneuver::kind`].
    pub segment: Option<&'static str>,
}

/// The heaviest weight a set may fly, lb (twice the design's heaviest).
pub const MAX_WEIGHT_LB: f64 = 130.0;

/// Simulate a set: a Latin hypercube of `6 * flights_per_class` design points, flight `i`
/// of class `DamageCase::ALL[i % 6]`. Parallel, and the same for a seed whatever the thread
/// count.
///
/// # Errors
/// The first [`SimError`].
pub fn simulate_set(spec: &SetSpec) -> Result<Vec<LabeledFlight>, SimError> {
    simulate_set_with_progress(spec, &indicatif::ProgressBar::hidden())
}

/// [`simulate_set`], advancing `progress` by one per flight.
///
/// # Errors
/// The first [`SimError`].
pub fn simulate_set_with_progress(
    spec: &SetSpec,
    progress: &indicatif::ProgressBar,
) -> Result<Vec<LabeledFlight>, SimError> {
    let n = spec.flights_per_class * DamageCase::ALL.len();
    progress.set_length(n as u64);
    simulate_set_part(spec, 0..n, progress)
}

/// The flights `part` of the set (by index, in the set's order): the same flights
/// [`simulate_set`] gives there, so a long set can be flown a part at a time. `progress`
/// advances by one per flight.
///
/// # Errors
/// The first [`SimError`].
pub fn simulate_set_part(
    spec: &SetSpec,
    part: std::ops::Range<usize>,
    progress: &indicatif::ProgressBar,
) -> Result<Vec<LabeledFlight>, SimError> {
    let n = spec.flights_per_class * DamageCase::ALL.len();
    let part = part.start.min(n)..part.end.min(n);
    let design = latin_hypercube(n, spec.seed);
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x6f6e_7365_7473_6565);
    let onsets: Vec<f64> = (0..n)
        .map(|_| match spec.onset {
            Onset::Fixed(t) => t,
            Onset::Range(a, b) => a + (b - a) * rng.random::<f64>(),
            Onset::Never => spec.duration_s,
        })
        .map(|t| (t / sim::DT).round() * sim::DT)
        .collect();
    if let Some(m) = &spec.mix
        && let problems = m.problems()
        && !problems.is_empty()
    {
        return Err(SimError::Invalid(problems.join("; ")));
    }
    if let Some(w) = spec.weight_lb
        && !(w.is_finite() && w > 0.0 && w <= MAX_WEIGHT_LB)
    {
        return Err(SimError::Invalid(format!(
            "weight {w} lb must be positive and at most {MAX_WEIGHT_LB} lb"
        )));
    }
    let design: Vec<DesignPoint> = match spec.weight_lb {
        None => design,
        Some(w) => design.iter().map(|d| d.at_weight(w)).collect(),
    };
    let realism = spec.realism(n);
    // Which flights strike in a turn, and where in it: a stream of its own, so that a set
    // without a turn share draws what it always drew.
    let turn_share = spec.mix.map_or(0.0, |m| m.turn_onset_share);
    if turn_share > 0.0 && (!spec.closed_loop || matches!(spec.onset, Onset::Fixed(_))) {
        return Err(SimError::Invalid(
            "a turn-onset share needs closed-loop flights and an onset range".into(),
        ));
    }
    let in_turn: Vec<Option<f64>> = match spec.onset {
        Onset::Range(..) if spec.closed_loop && turn_share > 0.0 => {
            let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x7475_726e_6f6e_7365);
            (0..n)
                .map(|_| {
                    let (u, v) = (rng.random::<f64>(), rng.random::<f64>());
                    (u < turn_share).then_some(v)
                })
                .collect()
        }
        _ => vec![None; n],
    };
    part.into_par_iter()
        .map(|i| {
            let class = match spec.onset {
                Onset::Never => DamageCase::Nominal,
                _ => DamageCase::ALL[i % DamageCase::ALL.len()],
            };
            let mut fs = FlightSpec::paper(design[i], class);
            fs.duration_s = spec.duration_s;
            let r = realism[i];
            fs.rate_hz = if r.companion.is_some() {
                sim::SIM_RATE_HZ
            } else {
                spec.rate_hz
            };
            fs.turbulence = r.turbulence;
            fs.sensor_noise = r.sensor_noise;
            fs.noise_scale = r.noise_scale;
            fs.noise_seed = spec
                .seed
                .wrapping_mul(0x9e37_79b9_7f4a_7c15)
                .wrapping_add(i as u64);
            if spec.closed_loop {
                let d = &design[i];
                fs.mission = Some(sim::mission::Mission::generate(
                    fs.noise_seed,
                    spec.duration_s,
                    d.altitude_ft,
                    d.airspeed_kt,
                    sim::min_level_tas_kt(d)?,
                ));
            }
            let onset = match (spec.onset, in_turn[i], &fs.mission) {
                (Onset::Range(a, b), Some(v), Some(m)) => {
                    onset_in_a_turn(m, a, b, v).unwrap_or(onsets[i])
                }
                _ => onsets[i],
            };
            fs.onset_s = onset;
            let run = sim::simulate(&fs)?;
            let flight = match &r.companion {
                Some(link) => companion::through(&run, link, fs.noise_seed, spec.rate_hz)?,
                None => run.flight,
            };
            // Grown sample by sample, its buffer may be half empty: a set of thousands of
            // flights is held whole, so it keeps only what it holds.
            let mut flight = flight;
            flight.samples.shrink_to_fit();
            // What the scorer would be handed: every kinematic value, and the commands unless
            // the stream leaves them out, known. One unknown value in a window would poison
            // the scales fitted over every window (a NaN sum) and teach the forest from a
            // window the daemon never scores.
            let commands = r.companion.is_none_or(|l| l.servo_outputs);
            let read = if commands { N_CHANNELS } else { N_KINEMATIC };
            if let Some((k, c)) = flight.samples.iter().enumerate().find_map(|(k, smp)| {
                smp[..read]
                    .iter()
                    .position(|v| !v.is_finite())
                    .map(|c| (k, c))
            }) {
                return Err(SimError::Invalid(format!(
                    "flight {i} ({}) of the set of seed {} has no {} at {:.3} s",
                    class.name(),
                    spec.seed,
                    Channel::ALL[c].name(),
                    flight.time_s(k)
                )));
            }
            progress.inc(1);
            let segment = fs
                .mission
                .as_ref()
                .and_then(|m| m.segments.get(m.segment_at(onset).0))
                .map(|s| s.maneuver.kind());
            Ok(LabeledFlight {
                class,
                onset_s: onset,
                design: design[i],
                flight,
                segment,
            })
        })
        .collect()
}

/// How windows of damaged flights are labelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Labeling {
    /// Every window of a damaged flight is labelled with its damage (the paper).
    Paper,
    /// A window is labelled damaged only if it holds samples after the onset; earlier windows
    /// of a damaged flight are nominal, since they hold no evidence of damage.
    Honest,
}

/// The training windows: the PCA matrix and its labels.
#[derive(Debug, Clone, PartialEq)]
pub struct Windows {
    /// Row-major `n x p` feature matrix.
    pub x: Vec<f32>,
    /// Rows.
    pub n: usize,
    /// Columns (features per window).
    pub p: usize,
    /// Class index of each row.
    pub y: Vec<u16>,
    /// Flight index of each row.
    pub flight: Vec<u32>,
}

/// Index of the sample that ends the window at time `t` in a flight: the nearest, the later of
/// two equally near, as the scorer ends its windows ([`window_end_index`]).
pub fn sample_index(f: &Flight, t: f64) -> usize {
    window_end_index(f.t0_s, f.rate_hz, t)
}

/// Label of the window of `lf` ending at `end_s`.
pub fn window_label(lf: &LabeledFlight, end_s: f64, labeling: Labeling) -> DamageCase {
    match labeling {
        Labeling::Paper => lf.class,
        Labeling::Honest if end_s > lf.onset_s + 1e-9 => lf.class,
        Labeling::Honest => DamageCase::Nominal,
    }
}

/// Which windows of a flight go into the training matrix, relative to its onset.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowPlan {
    /// Window length, s.
    pub window_s: f64,
    /// Spacing of the windows after the onset, s (paper: 0.5).
    pub step_s: f64,
    /// How long after the onset the spaced windows go, s (paper: to the end, 3 s).
    pub post_s: f64,
    /// Extra windows this long after the onset, s.
    pub early_s: Vec<f64>,
    /// Spacing of the windows before the onset, counted back from it, s (none fit in the
    /// paper's flights, whose onset is at the first full window).
    pub pre_step_s: f64,
}

impl WindowPlan {
    /// End times of the windows of `lf` that fit inside it, ascending.
    pub fn ends(&self, lf: &LabeledFlight) -> Vec<f64> {
        let end = lf.flight.duration_s() + lf.flight.t0_s;
        let first = lf.flight.t0_s + self.window_s;
        let o = lf.onset_s;
        let mut v = Vec::new();
        let mut k = 1;
        while self.pre_step_s > 0.0 && o - k as f64 * self.pre_step_s >= first - 1e-9 {
            v.push(o - k as f64 * self.pre_step_s);
            k += 1;
        }
        let mut k = 0;
        while k as f64 * self.step_s <= self.post_s + 1e-9 {
            v.push(o + k as f64 * self.step_s);
            k += 1;
        }
        v.extend(self.early_s.iter().map(|e| o + e));
        v.retain(|t| *t >= first - 1e-9 && *t <= end + 1e-9);
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
        v
    }
}

/// The smallest change of a command channel: one microsecond of ArduPlane's 400 us throw.
const COMMAND_STEP_PCT: f32 = 0.25;

/// The scales [`fit_scales`] fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FittedScales {
    /// The window block's, per channel.
    pub window: [f32; N_CHANNELS],
    /// The recent block's, per channel.
    pub recent: [f32; N_CHANNELS],
    /// The response block's (unit without one).
    pub response: [f32; features::N_RESPONSE],
    /// The short-change block's, per channel (unit without one).
    pub short: [f32; N_CHANNELS],
}

/// Fit the feature scales of `spec` on the planned windows of every flight (for
/// [`FeatureKind::Flight`], on those that hold no damage), and the recent, short and response
/// blocks' scales on those windows that hold no damage (the recent and short blocks' floored at
/// the channel's sensor noise, or 1e-3, and a command's at its step).
pub fn fit_scales(
    flights: &[LabeledFlight],
    spec: &FeatureSpec,
    plan: &WindowPlan,
) -> FittedScales {
    let mut fit = ScaleFit::default();
    let mut recent = ScaleFit::default();
    let mut response = ScaleFit::default();
    let mut short = ScaleFit::default();
    let w = spec.window_samples;
    for lf in flights {
        for e in plan.ends(lf) {
            let i = sample_index(&lf.flight, e);
            if i + 1 >= w && i < lf.flight.samples.len() {
                let win = &lf.flight.samples[i + 1 - w..=i];
                let undamaged = window_label(lf, e, Labeling::Honest) == DamageCase::Nominal;
                if undamaged || spec.kind != FeatureKind::Flight {
                    fit.add(spec.kind, win);
                }
                if undamaged {
                    recent.add_recent(spec.kind, win, spec.recent_samples, spec.recent_reference);
                    short.add_short(spec.kind, win, spec.short_rows, spec.short_step);
                    if spec.n_response() > 0 {
                        response.add_response(
                            spec.kind,
                            win,
                            spec.response_span(),
                            spec.response_airflow,
                        );
                    }
                }
            }
        }
    }
    let mut rs = recent.scales();
    let mut ss = if spec.short_rows > 0 {
        short.scales()
    } else {
        [1.0; N_CHANNELS]
    };
    for (c, r) in Channel::ALL
        .iter()
        .zip(rs.iter_mut())
        .chain(Channel::ALL.iter().zip(ss.iter_mut()))
    {
        // A command moves in steps of one microsecond of its output's 400 (0.25 %).
        let floor = if c.is_command() {
            COMMAND_STEP_PCT
        } else {
            crate::sim::turbulence::noise_sigma(*c).max(1e-3) as f32
        };
        *r = r.max(floor);
    }
    let mut ws = fit.scales();
    // A model that does not read the commands keeps unit scales for them (as its file does).
    if !spec.channels.commands() {
        for v in ws[N_KINEMATIC..]
            .iter_mut()
            .chain(&mut rs[N_KINEMATIC..])
            .chain(&mut ss[N_KINEMATIC..])
        {
            *v = 1.0;
        }
    }
    let mut rsp = [1.0f32; features::N_RESPONSE];
    if spec.n_response() > 0 {
        rsp.copy_from_slice(&response.scales()[..features::N_RESPONSE]);
    }
    FittedScales {
        window: ws,
        recent: rs,
        response: rsp,
        short: if spec.short_rows > 0 {
            ss
        } else {
            [1.0; N_CHANNELS]
        },
    }
}

/// [`windows`] of flights that are not needed afterwards: each chunk of flights' telemetry is
/// freed as soon as its windows are extracted, so that at scale (thousands of flights, whose
/// telemetry is as large as the window matrix) the two are never held whole at once. The
/// matrix is the one [`windows`] stacks, bit for bit. Returns it and the flights without their
/// samples (class, onset, design and segment kept).
pub fn windows_freeing(
    flights: Vec<LabeledFlight>,
    spec: &FeatureSpec,
    plan: &WindowPlan,
    labeling: Labeling,
) -> (Windows, Vec<LabeledFlight>) {
    /// Flights whose windows are extracted between frees (a few seconds of work each).
    const CHUNK: usize = 256;
    windows_freeing_by(flights, spec, plan, labeling, CHUNK)
}

fn windows_freeing_by(
    mut flights: Vec<LabeledFlight>,
    spec: &FeatureSpec,
    plan: &WindowPlan,
    labeling: Labeling,
    chunk: usize,
) -> (Windows, Vec<LabeledFlight>) {
    let w = spec.window_samples;
    let p = spec.n_features();
    let rows = planned_rows(&flights, w, plan);
    let y = rows
        .iter()
        .map(|&(k, e)| window_label(&flights[k], e, labeling).index() as u16)
        .collect();
    let mut x = vec![0.0f32; rows.len() * p];
    let mut done = 0usize;
    for start in (0..flights.len()).step_by(chunk.max(1)) {
        let end = (start + chunk.max(1)).min(flights.len());
        let n_rows = rows[done..].partition_point(|&(k, _)| k < end);
        extract_rows(
            &flights,
            spec,
            &rows[done..done + n_rows],
            &mut x[done * p..(done + n_rows) * p],
        );
        done += n_rows;
        for lf in &mut flights[start..end] {
            lf.flight.samples = Vec::new();
        }
        release_freed_pages();
    }
    let windows = Windows {
        n: rows.len(),
        p,
        y,
        flight: rows.iter().map(|&(k, _)| k as u32).collect(),
        x,
    };
    (windows, flights)
}

/// Hand the pages of freed blocks back to the system. glibc's allocator keeps a freed block that
/// sits below live ones (and, once a large block has been freed, serves blocks up to that size
/// from its arenas rather than by `mmap`), so the flights' buffers freed above would otherwise
/// stay resident beside the window matrix through the PCA. A no-op elsewhere.
fn release_freed_pages() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[allow(unsafe_code)]
    // SAFETY: malloc_trim only returns free pages to the kernel; it takes no pointer and
    // leaves every live allocation in place.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// The planned windows that fit their flight: (flight index, end time), in flight order.
fn planned_rows(flights: &[LabeledFlight], w: usize, plan: &WindowPlan) -> Vec<(usize, f64)> {
    let mut rows = Vec::new();
    for (k, lf) in flights.iter().enumerate() {
        for e in plan.ends(lf) {
            let i = sample_index(&lf.flight, e);
            if i + 1 >= w && i < lf.flight.samples.len() {
                rows.push((k, e));
            }
        }
    }
    rows
}

/// Extract the windows `rows` of `flights` into `x` (one row of `spec.n_features()` each).
fn extract_rows(
    flights: &[LabeledFlight],
    spec: &FeatureSpec,
    rows: &[(usize, f64)],
    x: &mut [f32],
) {
    let w = spec.window_samples;
    x.par_chunks_mut(spec.n_features().max(1))
        .zip(rows.par_iter())
        .for_each(|(out, &(k, e))| {
            let f = &flights[k].flight;
            let i = sample_index(f, e);
            features::extract(spec, &f.samples[i + 1 - w..=i], out);
        });
}

/// Stack the planned windows of every flight.
pub fn windows(
    flights: &[LabeledFlight],
    spec: &FeatureSpec,
    plan: &WindowPlan,
    labeling: Labeling,
) -> Windows {
    let w = spec.window_samples;
    let p = spec.n_features();
    let rows = planned_rows(flights, w, plan);
    let mut x = vec![0.0f32; rows.len() * p];
    extract_rows(flights, spec, &rows, &mut x);
    Windows {
        n: rows.len(),
        p,
        y: rows
            .iter()
            .map(|&(k, e)| window_label(&flights[k], e, labeling).index() as u16)
            .collect(),
        flight: rows.iter().map(|&(k, _)| k as u32).collect(),
        x,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::FeatureKind;

    #[test]
    fn an_onset_in_a_turn_falls_in_the_turning_time_inside_the_range() {
        use sim::mission::{Maneuver, Mission, Segment};
        let seg = |duration_s, maneuver| Segment {
            duration_s,
            maneuver,
            tas_kt: 80.0,
        };
        let turn = Maneuver::Turn { bank_deg: 30.0 };
        let m = Mission {
            segments: vec![
                seg(20.0, Maneuver::Straight),
                seg(10.0, turn),
                seg(15.0, Maneuver::Climb { gamma_deg: 3.0 }),
                seg(20.0, turn),
            ],
        };
        // Turning inside 15-55 s: 20-30 s and 45-55 s, 20 s in all.
        let at = |a, b, v| onset_in_a_turn(&m, a, b, v);
        let near = |t: Option<f64>, want: f64| t.is_some_and(|t| (t - want).abs() < 1e-9);
        assert!(near(at(15.0, 55.0, 0.0), 20.0));
        assert!(near(at(15.0, 55.0, 0.25), 25.0));
        assert!(near(at(15.0, 55.0, 0.75), 50.0));
        assert!(near(at(15.0, 55.0, 1.0), 55.0 - sim::DT));
        assert_eq!(at(32.0, 44.0, 0.5), None);
        // A set with every onset in a turn strikes its turning flights there, the others where
        // they were drawn; the same set without the share is unchanged by its existence.
        let mut spec = SetSpec::paper(11, 2, 50.0);
        spec.closed_loop = true;
        spec.duration_s = 40.0;
        spec.onset = Onset::Range(10.0, 35.0);
        let plain = simulate_set(&spec).unwrap();
        spec.mix = Some(Mix {
            turn_onset_share: 1.0,
            ..Mix::default()
        });
        let turned = simulate_set(&spec).unwrap();
        let turns = turned.iter().filter(|f| f.segment == Some("turn")).count();
        let before = plain.iter().filter(|f| f.segment == Some("turn")).count();
        assert!(turns > before, "{turns} against {before}");
        for (p, t) in plain.iter().zip(&turned) {
            assert!(t.segment == Some("turn") || t.onset_s == p.onset_s);
            assert!((10.0..=35.0).contains(&t.onset_s));
        }
        // A share needs closed loop and a range.
        spec.onset = Onset::Fixed(20.0);
        assert!(simulate_set(&spec).is_err());
    }

    #[test]
    fn seven_paper_windows_per_8s_flight_and_honest_labels() {
        let set = simulate_set(&SetSpec::paper(3, 1, 200.0)).unwrap();
        assert_eq!(set.len(), 6);
        let plan = WindowPlan {
            window_s: 5.0,
            step_s: 0.5,
            post_s: 3.0,
            early_s: vec![],
            pre_step_s: 5.0,
        };
        assert_eq!(plan.ends(&set[0]), vec![5.0, 5.5, 6.0, 6.5, 7.0, 7.5, 8.0]);
        let spec = FeatureSpec::unscaled(FeatureKind::Invariant, 1001);
        let w = windows(&set, &spec, &plan, Labeling::Honest);
        // The freeing variant stacks the same matrix, and frees every flight's telemetry.
        let (freed, left) = windows_freeing_by(set.clone(), &spec, &plan, Labeling::Honest, 4);
        assert_eq!((freed.n, freed.p), (w.n, w.p));
        assert!(freed.x == w.x && freed.y == w.y && freed.flight == w.flight);
        assert!(left.iter().all(|lf| lf.flight.samples.is_empty()));
        assert_eq!((w.n, w.p), (42, 13013));
        // The window ending at onset holds no post-onset sample: nominal.
        let wing = 1; // flight 1 is the wing flight
        let rows: Vec<u16> = (0..w.n)
            .filter(|&r| w.flight[r] == wing)
            .map(|r| w.y[r])
            .collect();
        assert_eq!(rows, vec![0, 1, 1, 1, 1, 1, 1]);
        let paper = windows(&set, &spec, &plan, Labeling::Paper);
        let rows: Vec<u16> = (0..paper.n)
            .filter(|&r| paper.flight[r] == wing)
            .map(|r| paper.y[r])
            .collect();
        assert_eq!(rows, vec![1; 7]);
    }

    #[test]
    fn mixed_companion_sets_draw_per_flight_and_arrive_on_the_grid() {
        let mut spec = SetSpec::paper(11, 2, 50.0);
        spec.closed_loop = true;
        spec.duration_s = 20.0;
        spec.onset = Onset::Range(8.0, 15.0);
        spec.companion = Some(Link::uniform(25.0));
        spec.mix = Some(Mix {
            w20_kt: Some((0.0, 30.0)),
            noise_scale: Some((0.0, 2.0)),
            latency_ms: Some((0.0, 50.0)),
            still_share: 0.0,
            top_share: 0.0,
            turn_onset_share: 0.0,
        });
        let r = spec.realism(12);
        assert_eq!(r, spec.realism(12));
        let kinds: std::collections::HashSet<_> = r.iter().map(|x| x.turbulence).collect();
        assert!(kinds.len() > 6, "{r:?}");
        assert!(r.iter().all(|x| (0.0..=2.0).contains(&x.noise_scale)));
        let lat: Vec<f64> = r.iter().map(|x| x.companion.unwrap().latency_ms).collect();
        assert!(lat.iter().all(|l| (0.0..=50.0).contains(l)) && lat[0] != lat[1]);
        // Mixing only the noise leaves the set's turbulence and the link's latency alone.
        let mut only = spec.clone();
        only.turbulence = Intensity::LIGHT;
        only.mix = Some(Mix {
            noise_scale: Some((0.5, 0.5)),
            ..Mix::default()
        });
        assert!(
            only.realism(3)
                .iter()
                .all(|x| x.turbulence == Intensity::LIGHT
                    && x.noise_scale == 0.5
                    && x.companion.unwrap().latency_ms == 0.0)
        );
        let set = simulate_set(&spec).unwrap();
        // The same bits (commands not known are NaN, which `==` never matches).
        assert_eq!(
            format!("{set:?}"),
            format!("{:?}", simulate_set(&spec).unwrap())
        );
        for lf in &set {
            assert_eq!(lf.flight.rate_hz, 50.0);
            assert!(
                lf.flight.t0_s < 0.2 && lf.flight.duration_s() > 19.5,
                "{}",
                lf.flight.t0_s
            );
        }
        let mut bad = spec.clone();
        bad.mix = Some(Mix {
            w20_kt: Some((20.0, 10.0)),
            ..Mix::default()
        });
        assert!(simulate_set(&bad).unwrap_err().to_string().contains("W20"));
    }

    /// A still-air share flies about that share of the flights in still air and spreads the
    /// rest over the W20 range; the other draws (the noise) stay what they were without it.
    #[test]
    fn a_still_air_share_flies_its_share_in_still_air_and_moves_no_other_draw() {
        let mut spec = SetSpec::paper(13, 100, 50.0);
        spec.mix = Some(Mix {
            w20_kt: Some((10.0, 20.0)),
            noise_scale: Some((0.0, 2.0)),
            ..Mix::default()
        });
        let plain = spec.realism(600);
        assert!(plain.iter().all(|r| r.turbulence != Intensity::None));
        spec.mix.as_mut().unwrap().still_share = 0.25;
        let shared = spec.realism(600);
        let still = shared
            .iter()
            .filter(|r| r.turbulence == Intensity::None)
            .count();
        assert!((120..=180).contains(&still), "{still} of 600 in still air");
        let mut tenths = Vec::new();
        for (a, b) in plain.iter().zip(&shared) {
            assert_eq!(a.noise_scale, b.noise_scale);
            if let Intensity::MilSpec(dkt) = b.turbulence {
                tenths.push(dkt);
            }
        }
        // The rest spread over the whole range, its bottom included.
        let (lo, hi) = (tenths.iter().min().unwrap(), tenths.iter().max().unwrap());
        assert!(
            (100..=102).contains(lo) && (198..=200).contains(hi),
            "{lo} {hi}"
        );
        spec.mix.as_mut().unwrap().still_share = 1.0;
        assert!(
            simulate_set(&spec)
                .unwrap_err()
                .to_string()
                .contains("still-air share")
        );
        spec.mix = Some(Mix {
            still_share: 0.5,
            ..Mix::default()
        });
        assert!(
            simulate_set(&spec)
                .unwrap_err()
                .to_string()
                .contains("W20 range")
        );
    }

    #[test]
    fn a_top_share_flies_its_share_at_the_top_of_the_range_and_moves_no_other_draw() {
        let mut spec = SetSpec::paper(17, 100, 50.0);
        spec.mix = Some(Mix {
            w20_kt: Some((8.0, 30.0)),
            noise_scale: Some((0.0, 2.0)),
            still_share: 0.2,
            ..Mix::default()
        });
        let plain = spec.realism(600);
        spec.mix.as_mut().unwrap().top_share = 0.5;
        let topped = spec.realism(600);
        let count = |r: &[Realism], t: Intensity| r.iter().filter(|x| x.turbulence == t).count();
        let at_top = count(&topped, Intensity::MODERATE);
        assert!((270..=330).contains(&at_top), "{at_top} of 600 at 30 kt");
        assert!(count(&plain, Intensity::MODERATE) < 10);
        // The still-air share and every other draw stay where they were.
        for (a, b) in plain.iter().zip(&topped) {
            assert_eq!(a.noise_scale, b.noise_scale);
            assert_eq!(
                a.turbulence == Intensity::None,
                b.turbulence == Intensity::None
            );
        }
        // The rest still spread over the whole range.
        let tenths: Vec<u16> = topped
            .iter()
            .filter_map(|r| match r.turbulence {
                Intensity::MilSpec(d) if d < 300 => Some(d),
                _ => None,
            })
            .collect();
        let (lo, hi) = (tenths.iter().min().unwrap(), tenths.iter().max().unwrap());
        assert!(
            (80..=85).contains(lo) && (290..300).contains(hi),
            "{lo} {hi}"
        );
        spec.mix.as_mut().unwrap().top_share = 0.8;
        assert!(
            simulate_set(&spec)
                .unwrap_err()
                .to_string()
                .contains("leave some flights to the range")
        );
    }

    /// A set received with the servo outputs (for a model that reads the commands) starts each
    /// flight once the first SERVO_OUTPUT_RAW is in, so every window holds the commands, and the
    /// scales fitted over a first window are the commands' own: one unknown command in a window
    /// used to turn their sums into NaN and leave every command unscaled (1.0) for the whole
    /// model.
    #[test]
    fn a_set_with_the_servo_outputs_has_every_command_and_fits_their_scales() {
        use crate::features::ChannelSet;
        let mut spec = SetSpec::paper(21, 2, 50.0);
        spec.closed_loop = true;
        spec.duration_s = 12.0;
        spec.onset = Onset::Range(8.0, 10.0);
        spec.turbulence = Intensity::LIGHT;
        let mut link = Link::uniform(50.0);
        link.servo_outputs = true;
        spec.companion = Some(link);
        let set = simulate_set(&spec).unwrap();
        for lf in &set {
            assert!(
                lf.flight
                    .samples
                    .iter()
                    .all(|s| s.iter().all(|v| v.is_finite()))
            );
            assert!(lf.flight.t0_s < 0.1, "{}", lf.flight.t0_s);
        }
        let mut fs = FeatureSpec::unscaled(FeatureKind::Flight, 251);
        fs.channels = ChannelSet::WithCommands;
        // Windows from the first whole one on: the earliest samples are in.
        let plan = WindowPlan {
            window_s: 5.0,
            step_s: 0.02,
            post_s: 0.0,
            early_s: vec![],
            pre_step_s: 0.02,
        };
        let scales = fit_scales(&set, &fs, &plan).window;
        for (c, v) in Channel::COMMANDS.iter().zip(&scales[N_KINEMATIC..]) {
            assert!(*v != 1.0 && v.is_finite() && *v > 0.0, "{}: {v}", c.name());
        }
        // A stream without them is refused with the flight and the channel named.
        let mut lost = spec.clone();
        lost.companion = Some(Link::uniform(50.0)).map(|mut l| {
            l.servo_outputs = true;
            l.servo_hz = 0.5;
            l
        });
        let e = simulate_set(&lost).map(|_| ()).unwrap_err().to_string();
        assert!(e.contains("cmd") || e.contains("stream"), "{e}");
    }

    /// `weight_lb` flies every flight of a set at that weight with its inertias scaled alike
    /// (an aircraft outside the design's range), and refuses a weight that is no weight.
    #[test]
    fn a_set_at_a_fixed_weight_scales_each_design_points_inertias() {
        let base = simulate_set(&SetSpec::paper(5, 1, 50.0)).unwrap();
        let mut spec = SetSpec::paper(5, 1, 50.0);
        spec.weight_lb = Some(78.0);
        let heavy = simulate_set(&spec).unwrap();
        for (a, b) in base.iter().zip(&heavy) {
            let k = 78.0 / a.design.weight_lb;
            assert_eq!(b.design.weight_lb, 78.0);
            assert!((b.design.iyy - k * a.design.iyy).abs() < 1e-12);
            assert_eq!(b.design.altitude_ft, a.design.altitude_ft);
            assert_ne!(a.flight.samples.last(), b.flight.samples.last());
        }
        for w in [0.0, -5.0, f64::NAN, 500.0] {
            spec.weight_lb = Some(w);
            let e = simulate_set(&spec).map(|_| ()).unwrap_err().to_string();
            assert!(e.contains("weight"), "{e}");
        }
    }

    #[test]
    fn sets_are_deterministic_and_seeds_differ() {
        let a = simulate_set(&SetSpec::paper(5, 1, 50.0)).unwrap();
        let b = simulate_set(&SetSpec::paper(5, 1, 50.0)).unwrap();
        assert_eq!(a, b);
        let c = simulate_set(&SetSpec::paper(6, 1, 50.0)).unwrap();
        assert_ne!(a[0].design, c[0].design);
        let mut r = SetSpec::paper(5, 2, 50.0);
        r.onset = Onset::Range(5.0, 20.0);
        r.duration_s = 25.0;
        let s = simulate_set(&r).unwrap();
        assert!(s.iter().all(|f| (5.0..=20.0).contains(&f.onset_s)));
        assert!(s.iter().any(|f| f.onset_s > 6.0));
        // A part of the set is those flights of the whole; past the end, none.
        let hidden = indicatif::ProgressBar::hidden();
        assert_eq!(simulate_set_part(&r, 3..9, &hidden).unwrap(), s[3..9]);
        assert_eq!(simulate_set_part(&r, 10..20, &hidden).unwrap(), s[10..]);
        // Never damaged: every flight nominal, however its place in the set.
        let mut never = r.clone();
        never.onset = Onset::Never;
        let n = simulate_set_part(&never, 0..6, &hidden).unwrap();
        assert!(
            n.iter().all(|f| f.class == DamageCase::Nominal),
            "{:?}",
            n.iter().map(|f| f.class).collect::<Vec<_>>()
        );
        assert_eq!(n[0].flight, s[0].flight, "the nominal slot flies as before");
        // In long flights, windows before the onset every 5 s, after it every 0.5 s for 3 s,
        // and the early ones.
        let plan = WindowPlan {
            window_s: 5.0,
            step_s: 0.5,
            post_s: 3.0,
            early_s: vec![0.1, 0.2],
            pre_step_s: 5.0,
        };
        let mut f = s[0].clone();
        f.onset_s = 17.0;
        assert_eq!(
            plan.ends(&f),
            vec![
                7.0, 12.0, 17.0, 17.1, 17.2, 17.5, 18.0, 18.5, 19.0, 19.5, 20.0
            ]
        );
    }
}

//! The whole training run of the paper's protocol: simulate the training and validation sets,
//! fit feature scales, PCA and the forest on the sliding windows, learn the rule on the
//! validation set's tick-by-tick traces, and assemble the [`Model`].

use indicatif::{ProgressBar, ProgressStyle};

use super::dataset::{self, LabeledFlight, Labeling, SetSpec};
use super::evaluate::{self, GridPoint};
use super::forest::{ForestParams, fit};
use super::pca::{PcaFit, fit_pca};
use crate::features::{ChannelSet, FeatureKind, FeatureSpec, RecentReference};
use crate::model::Model;
use crate::model::envelope::Envelope;
use crate::model::file::{Provenance, channel_infos, class_names};
use crate::model::rule::Rule;
use crate::telemetry::DamageCase;

/// Everything a training run needs.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Master seed; the sets' and the forest's seeds derive from it ([`TrainConfig::seeds`]).
    pub seed: u64,
    /// Training flights per class (paper: 100).
    pub flights_per_class: usize,
    /// Validation flights per class (paper: 50).
    pub validation_flights_per_class: usize,
    /// Test flights per class recorded in the provenance (paper: 100).
    pub test_flights_per_class: usize,
    /// Telemetry rate the model is trained for, Hz (must divide 200).
    pub rate_hz: f64,
    /// Window length, s (paper: 5).
    pub window_s: f64,
    /// Spacing of the training windows, s (paper: 0.5).
    pub window_step_s: f64,
    /// Scoring period, s (paper: 0.05).
    pub tick_period_s: f64,
    /// Damage onset of the training, validation and test flights (paper: 5 s).
    pub onset: dataset::Onset,
    /// Length of those flights, s (paper: 8).
    pub duration_s: f64,
    /// Extra training windows ending this long after the onset, s, besides the paper's 0.5 s
    /// grid (the shipped models: 0.1, 0.2, 0.3, 0.4). The paper's grid holds no damaged window
    /// younger than 0.5 s after onset, so without these the forest never sees the first tenths
    /// of a second of damage.
    pub early_windows_s: Vec<f64>,
    /// How long after the onset the spaced training windows go, s (the paper: 3, to the end
    /// of its flights).
    pub post_onset_s: f64,
    /// Spacing of the nominal windows before the onset, counted back from it, s (5: one window
    /// every 5 s; smaller: more of each flight's undamaged stretch in the nominal class).
    pub pre_onset_step_s: f64,
    /// Length of the recent-change feature block, s (0: none; see [`crate::features`]).
    pub recent_s: f64,
    /// Weight of the recent-change block.
    pub recent_weight: f32,
    /// Lags of the short-change block (0: none; see [`crate::features`]).
    pub short_lags: usize,
    /// Time between the short block's lags, s (their span within `recent_s`).
    pub short_step_s: f64,
    /// Weight of the short-change block.
    pub short_weight: f32,
    /// Spacing of the samples kept in the 5 s window block, s (0: every sample, as the paper;
    /// the shipped models: 0.02, i.e. 50 Hz, which keeps the basis in cache at 200 Hz).
    pub long_period_s: f64,
    /// Feature transform.
    pub features: FeatureKind,
    /// The channels the model reads: the kinematic ones, or the autopilot's commands too.
    pub channels: ChannelSet,
    /// What the recent block's changes are measured from.
    pub recent_reference: RecentReference,
    /// Weight of the response block (0: none; with the commands).
    pub response_weight: f32,
    /// How far back the response block is fitted, s (0: over the recent block).
    pub response_s: f64,
    /// The response fit takes each axis's airflow angle too
    /// ([`crate::features::FeatureSpec::response_airflow`]).
    pub response_airflow: bool,
    /// Window labelling.
    pub labeling: Labeling,
    /// CPVE threshold (paper: 0.99).
    pub cpve_threshold: f64,
    /// Trees (paper: 200).
    pub n_trees: usize,
    /// Nodes with at most this many bootstrap samples are not split (paper: 1, grown until
    /// pure); a larger value gives a smaller forest with smoother class probabilities.
    pub min_node_size: usize,
    /// Dryden turbulence in every set (off in the paper's protocol).
    pub turbulence: crate::sim::Intensity,
    /// Sensor noise in every set (off in the paper's protocol).
    pub sensor_noise: bool,
    /// Sensor noise as a multiple of the GTM 1-sigma values (with `sensor_noise`).
    pub noise_scale: f64,
    /// Closed loop: each flight's autopilot flies its own seeded mission (off in the paper's
    /// protocol: the open-loop turn).
    pub closed_loop: bool,
    /// Every set's telemetry as a companion computer receives it, through the daemon's
    /// ingest (none in the paper's protocol: the simulator's samples).
    pub companion: Option<crate::companion::Link>,
    /// Realism drawn per flight in every set (none in the paper's protocol).
    pub mix: Option<dataset::Mix>,
    /// Show progress bars.
    pub progress: bool,
    /// Use this alert rule instead of the one the validation search picks (the search still
    /// runs and its grid is reported).
    pub fixed_rule: Option<Rule>,
    /// How the PCA basis is fitted.
    pub pca: PcaRoute,
    /// Fit an out-of-envelope test into the model (none in the paper's protocol).
    pub envelope: Option<EnvelopeFit>,
    /// Round the PCA basis to half precision (`f16`) before the training windows are
    /// projected, so the forest is grown on the scores the on-board tick computes from the
    /// half-size basis it streams (see [`crate::model::pca`]). Off in the paper's protocol.
    pub half_precision_basis: bool,
    /// The rule search's false-alarm budget on long nominal flights of the sets' realism
    /// ([`RuleBudget`]); `None` (the paper's protocol): the validation flights only.
    pub rule_budget: Option<RuleBudget>,
    /// The lowest probability threshold the rule search tries (paper:
    /// [`evaluate::PAPER_GRID_FROM`], 0.400), in 0.025 steps up to 0.900.
    pub rule_grid_from: f32,
}

/// The rule search's false-alarm budget: the rule must give at most `false_alarms` on
/// `nominal_hours` of nominal flights ([`NOMINAL_FLIGHT_S`] long, a seed stream of their own,
/// the sets' realism), and among those the most accurate on the validation flights wins
/// ([`evaluate::search_rule_within_budget`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RuleBudget {
    /// Hours of nominal flight.
    pub nominal_hours: f64,
    /// False alarms allowed on them.
    pub false_alarms: usize,
    /// Search each damage class's own threshold and persistence too.
    pub per_class: bool,
    /// Search sums ([`crate::model::rule::SumRule`], [`evaluate::RuleGrid::sum_grid`]) beside
    /// the streaks, with drifts from this one up ([`evaluate::SUM_DRIFT_FROM`]: all of the
    /// grid); `None`: streaks only.
    pub sums: Option<f32>,
    /// Fly this share of the nominal flights in still air (0: the sets' realism as it is),
    /// the rest in the sets' W20 (their mixed range, or their fixed MIL-F-8785C level). A W20
    /// drawn uniformly from 0 kt is still air in a few flights only, and still air is where an
    /// autopilot moves the rudder least.
    pub still_share: f64,
    /// Fly this share of the nominal flights at the top of the sets' W20 range (0: none beyond
    /// the uniform draws): the roughest air the model is made for, where a false alarm is
    /// likeliest, which a uniform draw reaches in few flights.
    pub top_share: f64,
    /// The margin the rule keeps to the budget.
    pub margin: evaluate::RuleMargin,
}

/// Length of each nominal flight of the rule's false-alarm budget, s (the soak's).
pub const NOMINAL_FLIGHT_S: f64 = 120.0;

/// Nominal flights of the rule's budget flown and scored at a time.
pub const RULE_NOMINAL_PART: usize = 300;

/// Most hours of nominal flight the rule search takes.
pub const MAX_RULE_NOMINAL_HOURS: f64 = 1000.0;

impl TrainConfig {
    /// The paper's protocol with the project's invariant features and honest labels.
    pub fn paper(seed: u64) -> TrainConfig {
        TrainConfig {
            seed,
            flights_per_class: 100,
            validation_flights_per_class: 50,
            test_flights_per_class: 100,
            rate_hz: 200.0,
            window_s: 5.0,
            window_step_s: 0.5,
            tick_period_s: 0.05,
            onset: dataset::Onset::Fixed(5.0),
            duration_s: 8.0,
            early_windows_s: vec![0.1, 0.2, 0.3, 0.4],
            pre_onset_step_s: 5.0,
            post_onset_s: 3.0,
            recent_s: 0.5,
            recent_weight: 3.0,
            short_lags: 0,
            short_step_s: 0.1,
            short_weight: 3.0,
            long_period_s: 0.02,
            features: FeatureKind::Invariant,
            channels: ChannelSet::Kinematic,
            recent_reference: RecentReference::First,
            response_weight: 0.0,
            response_s: 0.0,
            response_airflow: false,
            labeling: Labeling::Honest,
            cpve_threshold: 0.99,
            n_trees: 200,
            min_node_size: 1,
            turbulence: crate::sim::Intensity::None,
            sensor_noise: false,
            noise_scale: 1.0,
            closed_loop: false,
            companion: None,
            mix: None,
            progress: false,
            fixed_rule: None,
            half_precision_basis: false,
            pca: PcaRoute::Auto,
            envelope: None,
            rule_budget: None,
            rule_grid_from: evaluate::PAPER_GRID_FROM,
        }
    }

    /// The nominal flights of the rule's false-alarm budget: [`NOMINAL_FLIGHT_S`] each, enough
    /// for the hours asked (a whole number per class slot of the set), never damaged, on a seed
    /// of their own (the master seed's fifth stream).
    ///
    /// # Errors
    /// [`TrainError::Config`] for a still-air share of sets with no MIL-F-8785C W20.
    pub fn rule_nominal_set(&self, b: &RuleBudget) -> Result<SetSpec, TrainError> {
        let flights = (b.nominal_hours * 3600.0 / NOMINAL_FLIGHT_S)
            .ceil()
            .max(1.0) as usize;
        let mut s = self.set(0, flights.div_ceil(DamageCase::ALL.len()));
        s.seed = self.seed.wrapping_mul(1_000_003).wrapping_add(5);
        s.onset = dataset::Onset::Never;
        s.duration_s = NOMINAL_FLIGHT_S;
        if b.still_share > 0.0 || b.top_share > 0.0 {
            let mut m = s.mix.unwrap_or_default();
            m.w20_kt = m.w20_kt.or(self.turbulence.w20_kt().map(|w| (w, w)));
            if m.w20_kt.is_none() {
                return Err(TrainError::Config(format!(
                    "a still-air or top-of-range share of the rule's nominal flights needs a MIL-F-8785C W20 (a mixed range or a fixed level), not {}",
                    self.turbulence.name()
                )));
            }
            m.still_share = b.still_share;
            m.top_share = b.top_share;
            s.mix = Some(m);
        }
        Ok(s)
    }

    /// Seeds of the training, validation and test sets and of the forest: distinct streams
    /// derived from the master seed.
    pub fn seeds(&self) -> [u64; 4] {
        let s = self.seed.wrapping_mul(1_000_003);
        [
            s.wrapping_add(1),
            s.wrapping_add(2),
            s.wrapping_add(3),
            s.wrapping_add(4),
        ]
    }

    /// The validation or test set of this configuration.
    pub fn set(&self, which: usize, flights_per_class: usize) -> SetSpec {
        let mut s = SetSpec::paper(self.seeds()[which], flights_per_class, self.rate_hz);
        s.onset = self.onset;
        s.duration_s = self.duration_s;
        s.turbulence = self.turbulence;
        s.sensor_noise = self.sensor_noise;
        s.noise_scale = self.noise_scale;
        s.closed_loop = self.closed_loop;
        s.companion = self.companion;
        if let Some(l) = &mut s.companion {
            l.servo_outputs = self.channels.commands();
        }
        s.mix = self.mix;
        s
    }

    /// The air, the sensors and the stream of the sets, as the model card names them.
    pub fn realism_name(&self) -> String {
        let m = self.mix.unwrap_or_default();
        let mut parts = Vec::new();
        if self.closed_loop {
            parts.push("closed loop".to_string());
        }
        parts.push(match m.w20_kt {
            Some((a, b)) if m.still_share > 0.0 => {
                let pct = (m.still_share * 1000.0).round() / 10.0;
                format!("W20 {a}:{b} kt, {pct} % still")
            }
            Some((a, b)) => format!("W20 {a}:{b} kt"),
            None => self.turbulence.name(),
        });
        if m.turn_onset_share > 0.0 {
            let pct = (m.turn_onset_share * 1000.0).round() / 10.0;
            parts.push(format!("{pct} % of onsets in turns"));
        }
        match (m.noise_scale, self.sensor_noise) {
            (Some((a, b)), _) => parts.push(format!("noise {a}:{b}x")),
            (None, true) => parts.push(format!("noise {}x", self.noise_scale)),
            (None, false) => {}
        }
        if self.channels.commands() {
            parts.push("with commands".into());
        }
        if let Some(l) = &self.companion {
            parts.push(format!("ATTITUDE {} Hz", l.attitude_hz));
            if l.autopilot != crate::companion::Autopilot::ArduPilot {
                parts.push(format!("{} messages", l.autopilot.name()));
            }
            if l.air_data_hz == 0.0 || l.autopilot == crate::companion::Autopilot::Px4 {
                parts.push("derived air data".into());
            } else if l.air_data_estimated {
                parts.push(format!("AOA_SSA {} Hz estimated", l.air_data_hz));
            }
            match m.latency_ms {
                Some((a, b)) => parts.push(format!("latency {a}:{b} ms")),
                None if l.latency_ms > 0.0 => parts.push(format!("latency {} ms", l.latency_ms)),
                None => {}
            }
        }
        parts.join(", ")
    }
}

/// How [`train`] fits the model's envelope ([`crate::model::envelope`]): the spreads of the
/// component scores over the nominal training windows, and each statistic's limit as a
/// quantile of its values over the validation flights' undamaged ticks (nominal flights, and
/// damaged ones up to their onset) times a margin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeFit {
    /// Quantile of the validation values (e.g. 0.999).
    pub quantile: f64,
    /// Factor on that quantile (e.g. 1.2).
    pub margin: f64,
    /// Windows in a row beyond a limit before OUT_OF_ENVELOPE.
    pub ticks: u32,
}

impl Default for EnvelopeFit {
    fn default() -> Self {
        EnvelopeFit {
            quantile: 0.999,
            margin: 1.2,
            ticks: 10,
        }
    }
}

/// How [`train`] fits the PCA basis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PcaRoute {
    /// The exact Gram route up to [`EXACT_PCA_MAX_WINDOWS`] windows, the randomized one above.
    #[default]
    Auto,
    /// The Gram route ([`fit_pca`]): exact, `n x n` memory.
    Exact,
    /// The randomized range finder ([`super::pca::fit_pca_randomized`]): streaming over the
    /// windows, for large sets.
    Randomized,
}

/// The most validation flights per class [`default_validation_flights_per_class`] asks for.
/// The rule's search needs the validation set's ticks whole, and scoring them is training's
/// longest stage at scale: with 1000 training flights per class, 250 validation flights per
/// class (1500 flights, 25 hours) gave the same learned rule and the same test card as 500, in
/// two and a half minutes less.
pub const VALIDATION_MAX_FLIGHTS_PER_CLASS: usize = 250;

/// The validation set's size when none is named: half the training flights per class, rounded
/// up, and at most [`VALIDATION_MAX_FLIGHTS_PER_CLASS`].
pub fn default_validation_flights_per_class(flights_per_class: usize) -> usize {
    flights_per_class
        .div_ceil(2)
        .min(VALIDATION_MAX_FLIGHTS_PER_CLASS)
}

/// The most windows [`PcaRoute::Auto`] fits by the exact route (its Gram matrix is 1.2 GB).
pub const EXACT_PCA_MAX_WINDOWS: usize = 12_000;

/// What a training run produced besides the model: the figures' data.
#[derive(Debug, Clone)]
pub struct TrainOutput {
    /// The model.
    pub model: Model,
    /// The PCA fit (singular values and CPVE curve: Figure 2).
    pub pca: PcaFit,
    /// Out-of-bag error after each number of trees (Figure 3).
    pub oob_error_by_trees: Vec<f64>,
    /// The validation grid.
    pub grid: Vec<GridPoint>,
    /// The validation flights.
    pub validation: Vec<LabeledFlight>,
    /// The rule search within the false-alarm budget, with the nominal hours it flew (`None`
    /// without a budget).
    pub rule_search: Option<(evaluate::BudgetedRule, f64)>,
}

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A configuration value is out of range.
    #[error("{0}")]
    Config(String),
    /// The simulator refused a flight.
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    /// The PCA failed.
    #[error("PCA: {0}")]
    Pca(#[from] super::pca::PcaError),
    /// The fitted basis does not make a projection (or its half-precision copy).
    #[error("PCA basis: {0}")]
    Projection(#[from] crate::model::pca::ProjectionError),
    /// The forest failed.
    #[error("forest: {0}")]
    Forest(#[from] super::forest::FitError),
    /// The assembled model does not validate.
    #[error("model: {0}")]
    Model(#[from] crate::model::LoadError),
}

pub(crate) fn stage(progress: bool, msg: &str) -> ProgressBar {
    let pb = if progress {
        ProgressBar::new_spinner()
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    pb.enable_steady_tick(std::time::Duration::from_millis(120));
    pb.set_message(msg.to_string());
    pb
}

pub(crate) fn bar(progress: bool, msg: &str) -> ProgressBar {
    let pb = if progress {
        ProgressBar::new(0)
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} [{elapsed_precise}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_message(msg.to_string());
    pb
}

/// The training flights and the window plan and feature spec fitted on them: everything
/// [`train`] does before it stacks the window matrix, shared with [`super::export`].
pub(crate) struct Prepared {
    /// The training set.
    pub(crate) train_set: SetSpec,
    /// Its flights.
    pub(crate) flights: Vec<LabeledFlight>,
    /// Which windows of each flight are taken.
    pub(crate) plan: dataset::WindowPlan,
    /// The feature spec, scales fitted on the training windows.
    pub(crate) spec: FeatureSpec,
    /// Earliest onset, s.
    pub(crate) onset_min_s: f64,
    /// Latest onset, s.
    pub(crate) onset_max_s: f64,
}

/// Check `cfg`, simulate the training flights and fit the feature spec: the first stages of
/// [`train`], in its order.
///
/// # Errors
/// [`TrainError::Config`] for a value out of range, [`TrainError::Sim`] from the simulator.
pub(crate) fn prepare(cfg: &TrainConfig) -> Result<Prepared, TrainError> {
    let ratio = crate::sim::SIM_RATE_HZ / cfg.rate_hz;
    if !(cfg.rate_hz > 0.0 && (ratio - ratio.round()).abs() < 1e-9) {
        return Err(TrainError::Config(format!(
            "rate {} Hz must divide 200 Hz",
            cfg.rate_hz
        )));
    }
    if cfg.flights_per_class == 0 || cfg.validation_flights_per_class == 0 {
        return Err(TrainError::Config(
            "at least one flight per class is needed".into(),
        ));
    }
    // The rule's nominal set is flown last: a problem with it is found first.
    if let Some(b) = &cfg.rule_budget
        && let Some(m) = cfg.rule_nominal_set(b)?.mix
        && let problems = m.problems()
        && !problems.is_empty()
    {
        return Err(TrainError::Config(format!(
            "the rule's nominal flights: {}",
            problems.join("; ")
        )));
    }
    if !(cfg.pre_onset_step_s.is_finite() && cfg.pre_onset_step_s >= 0.1) {
        return Err(TrainError::Config(format!(
            "the spacing of the windows before the onset, {} s, must be at least 0.1 s",
            cfg.pre_onset_step_s
        )));
    }
    if !(cfg.tick_period_s > 0.0 && cfg.window_step_s > 0.0 && cfg.window_s > 0.0) {
        return Err(TrainError::Config(
            "window, window step and tick period must be positive".into(),
        ));
    }
    if let Some(p) =
        crate::model::file::schedule_problem(cfg.window_s, cfg.tick_period_s, cfg.rate_hz)
    {
        return Err(TrainError::Config(format!("{p} (--tick-hz)")));
    }
    let train_set = cfg.set(0, cfg.flights_per_class);

    let pb = bar(cfg.progress, "simulating the training flights");
    let flights = dataset::simulate_set_with_progress(&train_set, &pb)?;
    pb.finish_with_message(format!("simulated {} training flights", flights.len()));

    let window_samples = (cfg.window_s * cfg.rate_hz).round() as usize + 1;
    let (onset_min_s, onset_max_s) = match cfg.onset {
        dataset::Onset::Fixed(t) => (t, t),
        dataset::Onset::Range(a, b) => (a, b),
        dataset::Onset::Never => (f64::NAN, f64::NAN),
    };
    if !(onset_min_s >= cfg.window_s && onset_max_s + 1e-9 < cfg.duration_s) {
        return Err(TrainError::Config(format!(
            "onsets {onset_min_s}..{onset_max_s} s must lie between the first full window ({} s) and the end ({} s)",
            cfg.window_s, cfg.duration_s
        )));
    }
    let plan = dataset::WindowPlan {
        window_s: cfg.window_s,
        step_s: cfg.window_step_s,
        post_s: cfg.post_onset_s,
        early_s: cfg.early_windows_s.clone(),
        pre_step_s: cfg.pre_onset_step_s,
    };
    let mut spec = FeatureSpec::unscaled(cfg.features, window_samples);
    spec.channels = cfg.channels;
    if !(cfg.recent_s >= 0.0 && cfg.recent_s <= cfg.window_s) {
        return Err(TrainError::Config(format!(
            "recent block {} s must be within the window",
            cfg.recent_s
        )));
    }
    if !(cfg.long_period_s >= 0.0 && cfg.long_period_s <= cfg.window_s) {
        return Err(TrainError::Config(format!(
            "window sample spacing {} s out of range",
            cfg.long_period_s
        )));
    }
    spec.long_stride = ((cfg.long_period_s * cfg.rate_hz).round() as usize).max(1);
    if cfg.recent_s > 0.0 {
        spec.recent_samples = ((cfg.recent_s * cfg.rate_hz).round() as usize + 1).max(2);
        spec.recent_weight = cfg.recent_weight;
        spec.recent_reference = cfg.recent_reference;
        spec.response_weight = cfg.response_weight;
        spec.response_airflow = cfg.response_airflow;
        if cfg.response_s > 0.0 {
            spec.response_samples = (cfg.response_s * cfg.rate_hz).round() as usize + 1;
        }
    }
    if cfg.short_lags > 0 {
        let step = (cfg.short_step_s * cfg.rate_hz).round();
        let span_s = cfg.short_step_s * cfg.short_lags as f64;
        if !(step >= 1.0 && span_s < cfg.recent_s) {
            return Err(TrainError::Config(format!(
                "a short block of {} lags {} s apart must be at least a sample apart and end within the {} s recent block",
                cfg.short_lags, cfg.short_step_s, cfg.recent_s
            )));
        }
        spec.short_rows = cfg.short_lags;
        spec.short_step = step as usize;
        spec.short_weight = cfg.short_weight;
    }
    if !(cfg.response_s.is_finite() && cfg.response_s >= 0.0 && cfg.response_s <= cfg.window_s) {
        return Err(TrainError::Config(format!(
            "response fit {} s must be within the window",
            cfg.response_s
        )));
    }
    if matches!(cfg.features, FeatureKind::Invariant | FeatureKind::Flight) {
        let fitted = dataset::fit_scales(&flights, &spec, &plan);
        spec.scales = fitted.window;
        spec.recent_scales = fitted.recent;
        spec.response_scales = fitted.response;
        spec.short_scales = fitted.short;
    }
    spec.validate().map_err(TrainError::Config)?;
    Ok(Prepared {
        train_set,
        flights,
        plan,
        spec,
        onset_min_s,
        onset_max_s,
    })
}

/// The mean and `1 / sd` of each component's scores over the rows labelled nominal (`1 / sd`
/// 0 for a component that does not vary there).
fn nominal_spread(scores: &[f32], t: usize, y: &[u16]) -> (Vec<f32>, Vec<f32>) {
    let mut sum = vec![0.0f64; t];
    let mut sum2 = vec![0.0f64; t];
    let mut n = 0usize;
    for (row, _) in scores.chunks_exact(t).zip(y).filter(|(_, c)| **c == 0) {
        n += 1;
        for k in 0..t {
            let v = f64::from(row[k]);
            sum[k] += v;
            sum2[k] += v * v;
        }
    }
    let n = n.max(1) as f64;
    (0..t)
        .map(|k| {
            let mean = sum[k] / n;
            let var = (sum2[k] / n - mean * mean).max(0.0);
            let inv = if var > 0.0 { 1.0 / var.sqrt() } else { 0.0 };
            (mean as f32, inv as f32)
        })
        .unzip()
}

/// Run the training.
///
/// # Errors
/// [`TrainError`] naming the stage that failed.
pub fn train(cfg: &TrainConfig) -> Result<TrainOutput, TrainError> {
    let Prepared {
        train_set,
        flights,
        plan,
        spec,
        onset_min_s,
        onset_max_s,
    } = prepare(cfg)?;
    let [train_seed, val_seed, test_seed, forest_seed] = cfg.seeds();
    let pb = stage(cfg.progress, "building the window matrix");
    // Where the plan takes a flight's windows, for the card.
    let window_offsets_s = {
        let mut probe = flights[0].clone();
        probe.onset_s = cfg.window_s;
        probe.flight.t0_s = 0.0;
        plan.ends(&probe).iter().map(|t| t - cfg.window_s).collect()
    };
    // The training flights' telemetry goes as their windows are stacked: at scale it is as
    // large as the window matrix, and nothing below reads it.
    let (w, _) = dataset::windows_freeing(flights, &spec, &plan, cfg.labeling);
    pb.finish_with_message(format!("window matrix {} x {}", w.n, w.p));

    let pb = stage(cfg.progress, "fitting the PCA");
    let randomized = match cfg.pca {
        PcaRoute::Auto => w.n > EXACT_PCA_MAX_WINDOWS,
        PcaRoute::Exact => false,
        PcaRoute::Randomized => true,
    };
    let pca = if randomized {
        super::pca::fit_pca_randomized(&w.x, w.n, w.p, cfg.cpve_threshold, None, forest_seed)?
    } else {
        fit_pca(&w.x, w.n, w.p, cfg.cpve_threshold, None)?
    };
    let mut projection = pca.to_projection()?;
    if cfg.half_precision_basis {
        projection = projection.rounded_to_f16()?;
    }
    pb.finish_with_message(format!(
        "PCA: {} components explain {:.4} of the variance",
        pca.n_components,
        pca.cpve
            .get(pca.n_components.saturating_sub(1))
            .copied()
            .unwrap_or(f64::NAN)
    ));

    // The forest's inputs: each window's scores, then its direct features (the vector's last).
    let k = projection.n_components();
    let direct = spec.n_direct();
    let t = k + direct;
    let mut scores = vec![0.0f32; w.n * t];
    for (r, out) in scores.chunks_exact_mut(t).enumerate() {
        let x = &w.x[r * w.p..(r + 1) * w.p];
        projection.project(x, &mut out[..k]);
        out[k..].copy_from_slice(&x[w.p - direct..]);
    }
    drop(w.x);
    let pb = stage(cfg.progress, &format!("growing {} trees", cfg.n_trees));
    let params = ForestParams {
        n_trees: cfg.n_trees,
        mtry: None,
        min_node_size: cfg.min_node_size,
        seed: forest_seed,
    };
    let fitres = fit(&scores, w.n, t, &w.y, DamageCase::ALL.len(), &params)?;
    pb.finish_with_message(format!(
        "forest: {} trees, {} nodes, OOB error {:.4}",
        fitres.forest.n_trees(),
        fitres.forest.n_nodes(),
        fitres.oob_error
    ));

    let envelope = cfg.envelope.map(|ef| {
        let (mut mean, mut inv_sd) = nominal_spread(&scores, t, &w.y);
        mean.truncate(k);
        inv_sd.truncate(k);
        Envelope {
            mean,
            inv_sd,
            // The limits come from the validation flights below.
            spe_limit: f32::MAX,
            t2_limit: f32::MAX,
            ticks: ef.ticks,
        }
    });
    let mut model = Model {
        channels: channel_infos(spec.channels),
        sample_rate_hz: cfg.rate_hz,
        window_s: cfg.window_s,
        tick_period_s: cfg.tick_period_s,
        features: spec,
        projection,
        forest: fitres.forest,
        rule: Rule::new(0.575, 2),
        classes: class_names(),
        provenance: Provenance {
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
            train_seed,
            validation_seed: val_seed,
            test_seed,
            forest_seed,
            train_flights_per_class: cfg.flights_per_class as u32,
            validation_flights_per_class: cfg.validation_flights_per_class as u32,
            test_flights_per_class: cfg.test_flights_per_class as u32,
            train_windows: w.n as u32,
            onset_min_s,
            onset_max_s,
            duration_s: train_set.duration_s,
            window_offsets_s,
            pre_onset_step_s: plan.pre_step_s,
            cpve: pca
                .cpve
                .get(pca.n_components.saturating_sub(1))
                .copied()
                .unwrap_or(f64::NAN),
            cpve_threshold: cfg.cpve_threshold,
            oob_error: fitres.oob_error,
            turbulence: if cfg.closed_loop || cfg.mix.is_some() || cfg.companion.is_some() {
                cfg.realism_name()
            } else {
                cfg.turbulence.name()
            },
            sensor_noise: cfg.sensor_noise
                || cfg
                    .mix
                    .and_then(|m| m.noise_scale)
                    .is_some_and(|r| r.1 > 0.0),
        },
        evaluation: None,
        envelope,
        gated: None,
        weight_check: None,
    };

    let pb = bar(
        cfg.progress,
        "simulating and scoring the validation flights tick by tick",
    );
    let validation =
        dataset::simulate_set_with_progress(&cfg.set(1, cfg.validation_flights_per_class), &pb)?;
    let traces = evaluate::traces(&model, &validation, false);
    let (probs, steps) = evaluate::rule_grid(cfg.rule_grid_from);
    let (mut rule, grid) =
        evaluate::search_thresholds(&validation, &traces, model.n_classes(), &probs, &steps);
    let mut rule_search = None;
    if let Some(b) = cfg.rule_budget {
        let spec = cfg.rule_nominal_set(&b)?;
        let n = spec.flights_per_class * DamageCase::ALL.len();
        let pb = bar(
            cfg.progress,
            "simulating and scoring the nominal flights of the rule's false-alarm budget",
        );
        pb.set_length(n as u64);
        // A part at a time: only what the search needs of each flight is kept.
        let mut grid = evaluate::RuleGrid::streaks(&probs, &steps);
        if let Some(from) = b.sums {
            let (drifts, limits) = evaluate::RuleGrid::sum_grid(from);
            grid = grid.with_sums(&drifts, &limits);
        }
        let mut fires = evaluate::NominalFires::new(model.n_classes(), &grid);
        for start in (0..n).step_by(RULE_NOMINAL_PART) {
            let part = dataset::simulate_set_part(&spec, start..start + RULE_NOMINAL_PART, &pb)?;
            fires.add(&evaluate::traces(&model, &part, false));
        }
        let hours = fires.len() as f64 * NOMINAL_FLIGHT_S / 3600.0;
        let found = evaluate::search_rule_within_budget(
            (&validation, &traces),
            &fires,
            b.false_alarms,
            b.per_class,
            b.margin,
        )
        .ok_or_else(|| {
            TrainError::Config(match b.margin {
                evaluate::RuleMargin::Fixed(m) => format!(
                    "no rule of the grid gives at most {} false alarms in {hours:.1} nominal hours with a margin of {m}",
                    b.false_alarms
                ),
                evaluate::RuleMargin::HeldOut => {
                    let (searched, rest) = evaluate::held_out_budgets(b.false_alarms);
                    format!(
                        "no margin up to {} holds: no rule of the grid searched on half of the {hours:.1} nominal hours within {searched} false alarms keeps within {rest} on the other half",
                        evaluate::HELD_OUT_MARGINS[evaluate::HELD_OUT_MARGINS.len() - 1],
                    )
                }
            })
        })?;
        pb.finish_with_message(format!(
            "rule within {} false alarms in {hours:.1} nominal hours (margin {}): {} ({} there), validation error {:.4}",
            b.false_alarms, found.margin, found.rule, found.nominal_false_alarms, found.validation_error
        ));
        rule = found.rule;
        rule_search = Some((found, hours));
    }
    model.rule = cfg.fixed_rule.unwrap_or(rule);
    if let (Some(ef), Some(e)) = (&cfg.envelope, model.envelope.as_mut()) {
        let (mut spe, mut t2) = (Vec::new(), Vec::new());
        for (lf, tr) in validation.iter().zip(&traces) {
            for (&t, st) in tr.t_s.iter().zip(&tr.envelope) {
                if lf.class == DamageCase::Nominal || t <= lf.onset_s + 1e-9 {
                    spe.push(st[0]);
                    t2.push(st[1]);
                }
            }
        }
        spe.sort_by(f64::total_cmp);
        t2.sort_by(f64::total_cmp);
        e.spe_limit = super::envelope::limit(&spe, ef);
        e.t2_limit = super::envelope::limit(&t2, ef);
    }
    pb.finish_with_message(format!(
        "learned rule: {rule}{}",
        match cfg.fixed_rule {
            Some(f) => format!("; using the given rule {f}"),
            None => String::new(),
        }
    ));
    model.validate()?;
    Ok(TrainOutput {
        model,
        pca,
        oob_error_by_trees: fitres.oob_error_by_trees,
        grid,
        validation,
        rule_search,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::companion::{Autopilot, Link};

    #[test]
    fn the_default_validation_set_is_half_the_training_flights_and_at_most_250() {
        assert_eq!(default_validation_flights_per_class(1), 1);
        assert_eq!(default_validation_flights_per_class(100), 50);
        assert_eq!(default_validation_flights_per_class(201), 101);
        assert_eq!(default_validation_flights_per_class(500), 250);
        assert_eq!(default_validation_flights_per_class(1000), 250);
    }

    #[test]
    fn the_realism_name_says_how_the_telemetry_arrived() {
        let mut c = TrainConfig {
            closed_loop: true,
            sensor_noise: true,
            companion: Some(Link::uniform(50.0)),
            ..TrainConfig::paper(1)
        };
        assert_eq!(
            c.realism_name(),
            "closed loop, none, noise 1x, ATTITUDE 50 Hz"
        );
        if let Some(l) = &mut c.companion {
            l.air_data_hz = 0.0;
        }
        assert!(
            c.realism_name()
                .ends_with("ATTITUDE 50 Hz, derived air data")
        );
        if let Some(l) = &mut c.companion {
            l.autopilot = Autopilot::Px4;
            l.air_data_hz = 50.0;
        }
        assert!(
            c.realism_name()
                .ends_with("ATTITUDE 50 Hz, px4 messages, derived air data"),
            "{}",
            c.realism_name()
        );
    }
}

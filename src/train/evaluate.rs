//! Tick-by-tick scoring of flights through the daemon's own scorer ([`ScorerCore`] on the
//! [`TelemetryClock`], the code `serve` and `score` run), the threshold search of paper
//! section 3.2 over the probabilities it produced, and the evaluation metrics.

use std::collections::BTreeMap;
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use std::sync::Arc;

use super::dataset::LabeledFlight;
use crate::ingest::Continuity;
use crate::model::Model;
use crate::model::file::EvalSummary;
use crate::model::rule::{ClassRule, Rule, RuleState, SumRule, sum_step};
use crate::scorer::{ScorerCore, TelemetryClock, TickOutcome};
use crate::telemetry::DamageCase;

/// How long after onset the rule may take, s (paper: 2 s).
pub const SEARCH_AFTER_ONSET_S: f64 = 2.0;

/// The confusion matrix's column of flights whose first alert was a false alarm (at or before
/// the onset, or on a nominal flight), whatever class it named.
pub const FALSE_ALARM: &str = "false_alarm";

/// One flight scored at every tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    /// Tick times, s: the period boundary each scored window ends on, from the first full
    /// window (`window_s + k * tick_period_s` for a record that starts at 0 s).
    pub t_s: Vec<f64>,
    /// Class probabilities, `t_s.len() x n_classes`, row-major.
    pub proba: Vec<f32>,
    /// Compute time of each tick (the sample that completes the window pushed, then the tick
    /// that scores it: features, projection, forest, rule), microseconds; empty unless timed.
    pub compute_us: Vec<f64>,
    /// The scorer's own first alert under the model's rule, unbounded in time: the tick time
    /// and the class. [`outcome`] with the model's rule agrees with it up to its time limit.
    pub alert: Option<(f64, DamageCase)>,
    /// The envelope statistics (SPE, T^2) of each tick's window; empty for a model without an
    /// envelope.
    pub envelope: Vec<[f64; 2]>,
    /// Per tick, whether the scorer held the flight out of its envelope after the tick's window
    /// ([`crate::scorer::ScoredWindow::flagged`]: what makes it say OUT_OF_ENVELOPE, alert or
    /// not); empty for a model without an envelope.
    pub flagged: Vec<bool>,
    /// Per tick, the member that scored the window ([`crate::scorer::ScoredWindow::member`]);
    /// empty for a model that is not gated.
    pub member: Vec<u8>,
    /// Per tick, the running average of the weight the flight implies, lb, NaN until it is
    /// ready ([`crate::scorer::ScoredWindow::implied_weight_lb`]); empty for a model without a
    /// weight check.
    pub implied_weight_lb: Vec<f64>,
}

/// Score `lf` at every tick from the first full window to the end, through the daemon's own
/// scorer: every sample pushed into a [`ScorerCore`] on the [`TelemetryClock`], as
/// `damage-monitor score` and `serve --clock telemetry` do, and every window it scores kept.
///
/// # Panics
/// If the scorer dropped or skipped a window of the flight, or scored one off its tick time:
/// a flight is a contiguous record, so either would be a fault of the scorer.
pub fn trace(model: &Arc<Model>, lf: &LabeledFlight, timed: bool) -> Trace {
    let f = &lf.flight;
    let nc = model.n_classes();
    // The window of a boundary ends at the sample nearest it: at most half a sample away (at
    // a tie, as on the 50 Hz grid every other 50 ms tick, the later sample).
    let half_sample = 0.5 / f.rate_hz + 1e-9;
    let mut core = ScorerCore::new(model.clone(), f64::INFINITY);
    let mut clock = TelemetryClock::new(model.tick_period_s);
    let mut tr = Trace {
        t_s: Vec::new(),
        proba: Vec::new(),
        compute_us: Vec::new(),
        alert: None,
        envelope: Vec::new(),
        flagged: Vec::new(),
        member: Vec::new(),
        implied_weight_lb: Vec::new(),
    };
    let gated = model.gated.is_some();
    let weighed = model.weight_check.is_some();

    // The first tick is the first period boundary with a full window behind it: `window_s`
    // for a record from 0 s, later for one that starts later (a companion stream's first
    // whole sample).
    let mut first_tick: Option<f64> = None;
    let mut keep = |out: &TickOutcome, tr: &mut Trace| {
        for w in out.scored.iter().flatten() {
            let t0 = *first_tick.get_or_insert_with(|| {
                let k = ((w.end_t_s - model.window_s) / model.tick_period_s).round();
                model.window_s + k * model.tick_period_s
            });
            let t = t0 + tr.t_s.len() as f64 * model.tick_period_s;
            assert!(
                (w.end_t_s - t).abs() <= half_sample,
                "the scorer scored the window ending at {} s where the tick at {t} s was due",
                w.end_t_s
            );
            tr.t_s.push(t);
            tr.proba.extend_from_slice(&w.proba[..nc]);
            if let Some(st) = &w.envelope {
                tr.envelope.push([st.spe, st.t2]);
                tr.flagged.push(w.flagged);
            }
            if gated {
                tr.member.push(w.member);
            }
            if weighed {
                tr.implied_weight_lb
                    .push(w.implied_weight_lb.unwrap_or(f64::NAN));
            }
        }
        if let Some(d) = out.detection
            && tr.alert.is_none()
        {
            tr.alert = tr.t_s.last().map(|&t| (t, d.class));
        }
    };
    for (i, s) in f.samples.iter().enumerate() {
        let start = timed.then(Instant::now);
        let before = tr.t_s.len();
        clock.push(
            &mut core,
            f.time_s(i),
            s,
            Continuity::Continuous,
            |_, out, _| keep(out, &mut tr),
        );
        if let Some(s) = start
            && tr.t_s.len() > before
        {
            tr.compute_us.push(s.elapsed().as_secs_f64() * 1e6);
        }
    }
    if let Some(last) = f.samples.len().checked_sub(1) {
        clock.finish(&mut core, f.time_s(last), |_, out, _| keep(out, &mut tr));
    }
    assert_eq!(
        (core.lagged_windows, clock.skipped),
        (0, 0),
        "the scorer dropped windows of a contiguous flight"
    );
    tr
}

/// Score every flight (in parallel when not timed; serially when timed, so the timings are
/// of one core undisturbed by the others).
pub fn traces(model: &Model, flights: &[LabeledFlight], timed: bool) -> Vec<Trace> {
    let model = Arc::new(model.clone());
    if timed {
        flights.iter().map(|lf| trace(&model, lf, true)).collect()
    } else {
        flights
            .par_iter()
            .map(|lf| trace(&model, lf, false))
            .collect()
    }
}

/// What the rule made of one flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// Predicted class (nominal: no alert).
    pub predicted: DamageCase,
    /// Time of the alert, s, if any.
    pub alert_s: Option<f64>,
    /// The alert came before the onset or on a nominal flight.
    pub false_alarm: bool,
}

/// Apply `rule` to a trace. Damaged flights are searched up to 2 s after onset
/// ([`SEARCH_AFTER_ONSET_S`], the paper's); nominal flights over their whole length. An alert at
/// or before the onset is a false alarm.
pub fn outcome(rule: &Rule, lf: &LabeledFlight, tr: &Trace, n_classes: usize) -> Outcome {
    outcome_within(rule, lf, tr, n_classes, SEARCH_AFTER_ONSET_S)
}

/// [`outcome`] with damaged flights searched up to `horizon_s` after the onset.
pub fn outcome_within(
    rule: &Rule,
    lf: &LabeledFlight,
    tr: &Trace,
    n_classes: usize,
    horizon_s: f64,
) -> Outcome {
    outcome_with(std::slice::from_ref(rule), lf, tr, n_classes, horizon_s)
}

/// [`outcome_within`] under each member's rule (`rules[k]` for the ticks member `k` scored,
/// [`Trace::member`]; the last rule for a member beyond them), the streaks restarting where
/// the member changes, as the scorer decides.
pub fn outcome_with(
    rules: &[Rule],
    lf: &LabeledFlight,
    tr: &Trace,
    n_classes: usize,
    horizon_s: f64,
) -> Outcome {
    let Some(last_rule) = rules.len().checked_sub(1) else {
        return Outcome {
            predicted: DamageCase::Nominal,
            alert_s: None,
            false_alarm: false,
        };
    };
    let mut member = None;
    let limit_s = if lf.class == DamageCase::Nominal {
        f64::INFINITY
    } else {
        lf.onset_s + horizon_s
    };
    let mut st = RuleState::default();
    for (k, row) in tr.proba.chunks_exact(n_classes).enumerate() {
        let t = tr.t_s[k];
        if t > limit_s + 1e-9 {
            break;
        }
        let m = tr
            .member
            .get(k)
            .map_or(0, |&m| usize::from(m))
            .min(last_rule);
        if member.is_some_and(|was| was != m) {
            st.reset();
        }
        member = Some(m);
        if let Some(c) = st.update(&rules[m], row) {
            let predicted = DamageCase::ALL
                .get(c)
                .copied()
                .unwrap_or(DamageCase::Nominal);
            return Outcome {
                predicted,
                alert_s: Some(t),
                false_alarm: lf.class == DamageCase::Nominal || t <= lf.onset_s + 1e-9,
            };
        }
    }
    Outcome {
        predicted: DamageCase::Nominal,
        alert_s: None,
        false_alarm: false,
    }
}

/// Detection-time statistics of one class, s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeStats {
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Largest.
    pub max: f64,
    /// Correct detections counted.
    pub n: usize,
}

pub use crate::stats::quantile;

impl TimeStats {
    /// Statistics of `v` (any order).
    pub fn of(v: &[f64]) -> TimeStats {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        TimeStats {
            mean: if s.is_empty() {
                f64::NAN
            } else {
                s.iter().sum::<f64>() / s.len() as f64
            },
            median: quantile(&s, 0.5),
            p95: quantile(&s, 0.95),
            max: s.last().copied().unwrap_or(f64::NAN),
            n: s.len(),
        }
    }
}

/// Tick compute statistics, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ComputeStats {
    /// Median.
    pub median: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// The rule's parameters as metrics.json names them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Thresholds {
    /// Probability threshold.
    pub probability: f64,
    /// Consecutive ticks.
    pub steps: u32,
    /// The classes held to a threshold and persistence of their own, by name (absent when
    /// none is).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub classes: BTreeMap<String, ClassRule>,
    /// The sum every class without a rule of its own is held to in place of the threshold
    /// and persistence above (absent when none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sum: Option<SumRule>,
    /// The classes held to a sum of their own, by name (absent when none is).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub sum_classes: BTreeMap<String, SumRule>,
}

impl Thresholds {
    /// The parameters of `rule`.
    pub fn of(rule: &Rule) -> Thresholds {
        Thresholds {
            probability: rule.probability as f64,
            steps: rule.steps,
            classes: rule.named_classes(),
            sum: rule.sum,
            sum_classes: rule.named_sum_classes(),
        }
    }

    /// The rule these are.
    pub fn rule(&self) -> Rule {
        let mut r = Rule::new(self.probability as f32, self.steps);
        r.sum = self.sum;
        for (k, d) in DamageCase::ALL.iter().enumerate() {
            if let Some(c) = self.classes.get(d.name()) {
                r = r.with_class(k, c.probability, c.steps);
            } else if let Some(u) = self.sum_classes.get(d.name()) {
                r = r.with_class_sum(k, u.drift, u.limit);
            }
        }
        r
    }
}

/// The evaluation metrics (the keys of metrics.json).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    /// How long after the onset a damaged flight's alert is searched for, s (an alert after it
    /// is a miss).
    pub horizon_s: f64,
    /// Flights evaluated.
    pub flights: usize,
    /// Class names.
    pub classes: Vec<String>,
    /// True class -> predicted class -> count ("nominal": no alert; [`FALSE_ALARM`]: the first
    /// alert was a false alarm, counted there instead of under the class it named). The
    /// diagonal is the flights counted correct: its sum over `flights` is `accuracy`.
    pub confusion: BTreeMap<String, BTreeMap<String, usize>>,
    /// Fraction of flights classified correctly (a false alarm is never correct).
    pub accuracy: f64,
    /// Damaged flights without any alert.
    pub false_negatives: usize,
    /// Alerts before the onset or on nominal flights.
    pub false_alarms: usize,
    /// Per damage class, over correct detections.
    pub detection_time_s: BTreeMap<String, TimeStats>,
    /// The rule evaluated.
    pub thresholds: Thresholds,
    /// Per-tick compute time.
    pub tick_compute_us: ComputeStats,
    /// How often the envelope test flagged the flights (models with an envelope).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub out_of_envelope: Option<EnvelopeRates>,
    /// Closed loop: the same by what the mission was flying at the onset (`level`, `turn`,
    /// `climb`, `descent`).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub by_segment: BTreeMap<String, SegmentRates>,
    /// Closed loop: per segment, per class, `[flights, correct]`: which classes a segment's
    /// accuracy is lost in.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub by_segment_class: BTreeMap<String, BTreeMap<String, [usize; 2]>>,
    /// A gated model: the rough-air member's rule and how much it scored.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gate: Option<GateRates>,
    /// Per damage class, the share of its flights told (and mistold) by each time after the
    /// onset, up to the horizon.
    pub detection_curve: DetectionCurve,
}

/// How soon the damaged flights are told ([`Metrics::detection_curve`]): the share of each
/// damage class's flights whose first alert after the onset named their class, and the share
/// whose first alert named another, by each time after the onset. A flight whose first alert
/// was a false alarm is in neither. Every point counts every flight of its class: the curve
/// stops where the flight that ends soonest after its onset ends, if that is before the horizon.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DetectionCurve {
    /// Time between points, s: point `k` is `(k + 1) * step_s` after the onset.
    pub step_s: f64,
    /// The last point's time after the onset, s.
    pub until_s: f64,
    /// Damage class -> share of its flights detected with their class by each point.
    pub correct: BTreeMap<String, Vec<f64>>,
    /// Damage class -> share of its flights whose first alert named another class by each point.
    pub misclassified: BTreeMap<String, Vec<f64>>,
}

/// One damaged flight as [`DetectionCurve`] counts it: its class, how long after the onset its
/// trace runs, s, and its first alert after the onset (seconds after it, and whether it named
/// the class), if any.
type Told = (DamageCase, f64, Option<(f64, bool)>);

impl DetectionCurve {
    /// The curve's time step, s.
    pub const STEP_S: f64 = 0.1;
    /// The times after the onset the printed summary and the report's table give, s.
    pub const MARKS_S: [f64; 7] = [0.3, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0];

    /// The curve of the damaged flights' [`Told`], up to `horizon_s`.
    fn of(flights: &[Told], horizon_s: f64) -> DetectionCurve {
        let observed = flights
            .iter()
            .map(|f| f.1)
            .fold(horizon_s, f64::min)
            .max(0.0);
        // The points are whole steps; a tick's time carries float error, hence the slack.
        let n = ((observed + 1e-6) / Self::STEP_S).floor() as usize;
        let mut correct = BTreeMap::new();
        let mut misclassified = BTreeMap::new();
        for class in DamageCase::DAMAGED {
            let of_class: Vec<_> = flights.iter().filter(|f| f.0 == class).collect();
            let share = |right: bool| -> Vec<f64> {
                (1..=n)
                    .map(|k| {
                        let t = k as f64 * Self::STEP_S + 1e-6;
                        let told = of_class
                            .iter()
                            .filter(|f| f.2.is_some_and(|(a, ok)| ok == right && a <= t))
                            .count();
                        told as f64 / of_class.len().max(1) as f64
                    })
                    .collect()
            };
            correct.insert(class.name().to_string(), share(true));
            misclassified.insert(class.name().to_string(), share(false));
        }
        DetectionCurve {
            step_s: Self::STEP_S,
            until_s: n as f64 * Self::STEP_S,
            correct,
            misclassified,
        }
    }

    /// The times of [`Self::MARKS_S`] the curve reaches, s.
    pub fn marks(&self) -> Vec<f64> {
        Self::MARKS_S
            .into_iter()
            .filter(|&t| t <= self.until_s + 1e-9)
            .collect()
    }

    /// The share of `class`'s flights detected with their class by `t_s` after the onset, if
    /// the curve reaches that far.
    pub fn correct_by(&self, class: &str, t_s: f64) -> Option<f64> {
        Self::at(self.correct.get(class)?, t_s, self.step_s)
    }

    /// The share of `class`'s flights whose first alert named another class by `t_s`.
    pub fn misclassified_by(&self, class: &str, t_s: f64) -> Option<f64> {
        Self::at(self.misclassified.get(class)?, t_s, self.step_s)
    }

    fn at(v: &[f64], t_s: f64, step_s: f64) -> Option<f64> {
        let k = (t_s / step_s + 1e-6).floor() as usize;
        if k == 0 {
            return (t_s >= 0.0).then_some(0.0);
        }
        v.get(k - 1).copied()
    }
}

/// How a gated model's members shared the flights ([`metrics_with`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GateRates {
    /// The rough-air member's rule (`thresholds` is the calm one's).
    pub rough_thresholds: Thresholds,
    /// Share of every tick scored by the rough-air member.
    pub rough_ticks: f64,
    /// Share of the nominal flights with any tick scored by it.
    pub nominal_flights_rough: f64,
    /// Share of the damaged flights with any tick scored by it.
    pub damaged_flights_rough: f64,
    /// Changes of member within a flight, over all flights.
    pub switches: usize,
}

/// Accuracy and detection of the flights whose onset fell in one kind of mission segment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SegmentRates {
    /// Flights (every class).
    pub flights: usize,
    /// Of them, classified correctly.
    pub correct: usize,
    /// `correct / flights`.
    pub accuracy: f64,
    /// Damaged flights among them.
    pub damaged: usize,
    /// Damaged flights detected with the right class after the onset.
    pub detected: usize,
    /// Their mean detection time after the onset, s (NaN: none).
    pub mean_detection_s: f64,
}

/// Fractions of ticks the envelope test flagged ([`Trace::flagged`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EnvelopeRates {
    /// Over every tick of the nominal flights.
    pub nominal_ticks: f64,
    /// Over the ticks of the damaged flights after their onset.
    pub damaged_ticks_after_onset: f64,
    /// Over the ticks of the damaged flights up to their onset (undamaged flight).
    pub damaged_ticks_before_onset: f64,
    /// Nominal flights flagged at least once.
    pub nominal_flights_flagged: usize,
    /// Damaged flights flagged before their first alert (or with no alert).
    pub damaged_flights_flagged_before_alert: usize,
    /// Flights whose first alert was a false alarm (on a nominal flight, or at or before the
    /// onset).
    pub false_alarm_flights: usize,
    /// Of them, those the envelope test flagged first: out of envelope said before the false
    /// damage alert.
    pub false_alarms_flagged_first: usize,
}

impl Metrics {
    /// The summary stored inside the model file (`Model::evaluation`) and shown by `validate`:
    /// accuracy, misses, false alarms, mean detection per damage class, the confusion matrix
    /// (its [`FALSE_ALARM`] column last in every row).
    pub fn summary(&self) -> EvalSummary {
        EvalSummary {
            flights: self.flights as u32,
            accuracy: self.accuracy,
            false_negatives: self.false_negatives as u32,
            false_alarms: self.false_alarms as u32,
            mean_detection_s: DamageCase::DAMAGED
                .iter()
                .map(|d| self.detection_time_s[d.name()].mean)
                .collect(),
            confusion: DamageCase::ALL
                .iter()
                .map(|t| {
                    let row = self.confusion.get(t.name());
                    DamageCase::ALL
                        .iter()
                        .map(|p| p.name())
                        .chain([FALSE_ALARM])
                        .map(|p| row.and_then(|r| r.get(p)).map_or(0, |&n| n as u32))
                        .collect()
                })
                .collect(),
        }
    }
}

/// The lines `train` and `evaluate` print: accuracy and the rule, detection times per class,
/// tick compute.
impl std::fmt::Display for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "accuracy {:.4}, false negatives {}, false alarms {}, rule {}{}",
            self.accuracy,
            self.false_negatives,
            self.false_alarms,
            self.thresholds.rule(),
            if self.horizon_s == SEARCH_AFTER_ONSET_S {
                String::new()
            } else {
                format!(
                    ", alerts searched up to {} s after the onset",
                    self.horizon_s
                )
            }
        )?;
        for (c, t) in &self.detection_time_s {
            writeln!(
                f,
                "  {c:<11} detected {:>3}, mean {:.3} s, median {:.3} s, p95 {:.3} s, max {:.3} s",
                t.n, t.mean, t.median, t.p95, t.max
            )?;
        }
        let curve = &self.detection_curve;
        let at = curve.marks();
        if !at.is_empty() {
            let marks: Vec<String> = at.iter().map(|t| format!("{t}")).collect();
            write!(f, "  told by {} s after onset:", marks.join(" / "))?;
            for c in DamageCase::DAMAGED {
                let shares: Vec<String> = at
                    .iter()
                    .filter_map(|&t| curve.correct_by(c.name(), t))
                    .map(|v| format!("{v:.2}"))
                    .collect();
                write!(f, " {} {}", c.name(), shares.join(" / "))?;
            }
            writeln!(f)?;
        }
        if let Some(e) = &self.out_of_envelope {
            writeln!(
                f,
                "  out of envelope: {:.3} % of nominal ticks ({} flights), {:.3} % of damaged ticks before onset, {:.1} % after; {} damaged flights flagged before their alert; {} of {} false alarms flagged first",
                100.0 * e.nominal_ticks,
                e.nominal_flights_flagged,
                100.0 * e.damaged_ticks_before_onset,
                100.0 * e.damaged_ticks_after_onset,
                e.damaged_flights_flagged_before_alert,
                e.false_alarms_flagged_first,
                e.false_alarm_flights
            )?;
        }
        if let Some(g) = &self.gate {
            writeln!(
                f,
                "  gated: rough-air rule {}; rough-air member on {:.1} % of ticks, {:.0} % of nominal and {:.0} % of damaged flights; {} member changes",
                g.rough_thresholds.rule(),
                100.0 * g.rough_ticks,
                100.0 * g.nominal_flights_rough,
                100.0 * g.damaged_flights_rough,
                g.switches
            )?;
        }
        for (k, r) in &self.by_segment {
            writeln!(
                f,
                "  onset in a {k} segment: {} flights, accuracy {:.4}; {} of {} damaged detected, mean {:.3} s",
                r.flights, r.accuracy, r.detected, r.damaged, r.mean_detection_s
            )?;
        }
        let c = &self.tick_compute_us;
        write!(
            f,
            "  tick compute: median {:.1} us, p99 {:.1} us, max {:.1} us",
            c.median, c.p99, c.max
        )
    }
}

/// Whether an outcome is correct.
pub fn correct(lf: &LabeledFlight, o: &Outcome) -> bool {
    o.predicted == lf.class && !o.false_alarm
}

/// Metrics of `rule` over scored flights, damaged flights searched up to
/// [`SEARCH_AFTER_ONSET_S`] after the onset (the paper's horizon).
pub fn metrics(
    rule: &Rule,
    flights: &[LabeledFlight],
    traces: &[Trace],
    n_classes: usize,
) -> Metrics {
    metrics_within(rule, flights, traces, n_classes, SEARCH_AFTER_ONSET_S)
}

/// [`metrics`] with damaged flights searched up to `horizon_s` after the onset.
pub fn metrics_within(
    rule: &Rule,
    flights: &[LabeledFlight],
    traces: &[Trace],
    n_classes: usize,
    horizon_s: f64,
) -> Metrics {
    metrics_with(
        std::slice::from_ref(rule),
        flights,
        traces,
        n_classes,
        horizon_s,
    )
}

/// [`metrics_within`] under each member's rule ([`outcome_with`]): a gated model's
/// ([`Model::rules`]). The first rule is the `thresholds`; with two, `gate` gives the second
/// and how much of the flights the rough-air member scored.
///
/// # Panics
/// If `rules` is empty.
pub fn metrics_with(
    rules: &[Rule],
    flights: &[LabeledFlight],
    traces: &[Trace],
    n_classes: usize,
    horizon_s: f64,
) -> Metrics {
    let rule = &rules[0];
    let names: Vec<String> = DamageCase::ALL
        .iter()
        .map(|d| d.name().to_string())
        .collect();
    let mut confusion: BTreeMap<String, BTreeMap<String, usize>> = names
        .iter()
        .map(|t| {
            let columns = names.iter().map(String::as_str).chain([FALSE_ALARM]);
            (t.clone(), columns.map(|p| (p.to_string(), 0)).collect())
        })
        .collect();
    let mut right = 0;
    let mut false_negatives = 0;
    let mut false_alarms = 0;
    let mut times: BTreeMap<DamageCase, Vec<f64>> = BTreeMap::new();
    let mut compute: Vec<f64> = Vec::new();
    // Per segment: flights, correct, damaged, detection times.
    let mut segments: BTreeMap<&str, (usize, usize, usize, Vec<f64>)> = BTreeMap::new();
    let mut told = Vec::new();
    let mut by_segment_class: BTreeMap<String, BTreeMap<String, [usize; 2]>> = BTreeMap::new();
    for (lf, tr) in flights.iter().zip(traces) {
        compute.extend_from_slice(&tr.compute_us);
        let o = outcome_with(rules, lf, tr, n_classes, horizon_s);
        if lf.class != DamageCase::Nominal {
            let observed = tr.t_s.last().map_or(0.0, |t| t - lf.onset_s);
            let first = o
                .alert_s
                .filter(|_| !o.false_alarm)
                .map(|t| (t - lf.onset_s, o.predicted == lf.class));
            told.push((lf.class, observed, first));
        }
        if let Some(seg) = lf.segment {
            let c = by_segment_class
                .entry(seg.to_string())
                .or_default()
                .entry(lf.class.name().to_string())
                .or_insert([0, 0]);
            c[0] += 1;
            c[1] += usize::from(correct(lf, &o));
            let e = segments.entry(seg).or_default();
            e.0 += 1;
            e.1 += usize::from(correct(lf, &o));
            if lf.class != DamageCase::Nominal {
                e.2 += 1;
                if let (true, Some(t)) = (correct(lf, &o), o.alert_s) {
                    e.3.push(t - lf.onset_s);
                }
            }
        }
        let column = if o.false_alarm {
            FALSE_ALARM
        } else {
            o.predicted.name()
        };
        if let Some(row) = confusion.get_mut(lf.class.name()) {
            *row.entry(column.to_string()).or_insert(0) += 1;
        }
        if correct(lf, &o) {
            right += 1;
            if let (true, Some(t)) = (lf.class != DamageCase::Nominal, o.alert_s) {
                times.entry(lf.class).or_default().push(t - lf.onset_s);
            }
        }
        if o.false_alarm {
            false_alarms += 1;
        }
        if lf.class != DamageCase::Nominal && o.alert_s.is_none() {
            false_negatives += 1;
        }
    }
    compute.sort_by(f64::total_cmp);
    let out_of_envelope = traces
        .iter()
        .any(|t| !t.flagged.is_empty())
        .then(|| envelope_rates(flights, traces));
    let by_segment = segments
        .into_iter()
        .map(|(k, (n, right, damaged, t))| {
            let r = SegmentRates {
                flights: n,
                correct: right,
                accuracy: right as f64 / n.max(1) as f64,
                damaged,
                detected: t.len(),
                mean_detection_s: if t.is_empty() {
                    f64::NAN
                } else {
                    t.iter().sum::<f64>() / t.len() as f64
                },
            };
            (k.to_string(), r)
        })
        .collect();
    let gate = rules.get(1).map(|r| {
        let ticks: usize = traces.iter().map(|t| t.member.len()).sum();
        let rough: usize = traces
            .iter()
            .map(|t| t.member.iter().filter(|&&m| m != 0).count())
            .sum();
        let rough_share = |class: bool| {
            let (mut n, mut k) = (0usize, 0usize);
            for (lf, t) in flights.iter().zip(traces) {
                if (lf.class == DamageCase::Nominal) == class {
                    n += 1;
                    k += usize::from(t.member.iter().any(|&m| m != 0));
                }
            }
            k as f64 / n.max(1) as f64
        };
        GateRates {
            rough_thresholds: Thresholds::of(r),
            rough_ticks: rough as f64 / ticks.max(1) as f64,
            nominal_flights_rough: rough_share(true),
            damaged_flights_rough: rough_share(false),
            switches: traces
                .iter()
                .map(|t| t.member.windows(2).filter(|w| w[0] != w[1]).count())
                .sum(),
        }
    });
    Metrics {
        gate,
        by_segment,
        by_segment_class,
        horizon_s,
        detection_curve: DetectionCurve::of(&told, horizon_s),
        flights: flights.len(),
        classes: names,
        confusion,
        accuracy: right as f64 / flights.len().max(1) as f64,
        false_negatives,
        false_alarms,
        detection_time_s: DamageCase::DAMAGED
            .iter()
            .map(|d| {
                (
                    d.name().to_string(),
                    TimeStats::of(times.get(d).map_or(&[][..], |v| &v[..])),
                )
            })
            .collect(),
        thresholds: Thresholds::of(rule),
        tick_compute_us: ComputeStats {
            median: quantile(&compute, 0.5),
            p99: quantile(&compute, 0.99),
            max: compute.last().copied().unwrap_or(f64::NAN),
        },
        out_of_envelope,
    }
}

fn envelope_rates(flights: &[LabeledFlight], traces: &[Trace]) -> EnvelopeRates {
    // (flagged, ticks) for nominal flights, damaged after onset, damaged up to onset.
    let mut n = [(0usize, 0usize); 3];
    let mut nominal_flagged = 0;
    let mut damaged_flagged = 0;
    let (mut false_alarms, mut flagged_first) = (0, 0);
    for (lf, tr) in flights.iter().zip(traces) {
        let alert_t = tr.alert.map_or(f64::INFINITY, |(t, _)| t);
        if alert_t.is_finite() && (lf.class == DamageCase::Nominal || alert_t <= lf.onset_s + 1e-9)
        {
            false_alarms += 1;
            let first = tr
                .t_s
                .iter()
                .zip(&tr.flagged)
                .any(|(&t, &f)| f && t < alert_t);
            flagged_first += usize::from(first);
        }
        let mut any = false;
        for (&t, &f) in tr.t_s.iter().zip(&tr.flagged) {
            let k = if lf.class == DamageCase::Nominal {
                0
            } else if t > lf.onset_s + 1e-9 {
                1
            } else {
                2
            };
            n[k].1 += 1;
            n[k].0 += usize::from(f);
            any |= f && (lf.class == DamageCase::Nominal || t < alert_t);
        }
        match (lf.class == DamageCase::Nominal, any) {
            (true, true) => nominal_flagged += 1,
            (false, true) => damaged_flagged += 1,
            _ => {}
        }
    }
    let frac = |(f, t): (usize, usize)| f as f64 / t.max(1) as f64;
    EnvelopeRates {
        nominal_ticks: frac(n[0]),
        damaged_ticks_after_onset: frac(n[1]),
        damaged_ticks_before_onset: frac(n[2]),
        nominal_flights_flagged: nominal_flagged,
        damaged_flights_flagged_before_alert: damaged_flagged,
        false_alarm_flights: false_alarms,
        false_alarms_flagged_first: flagged_first,
    }
}

/// One point of the threshold grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GridPoint {
    /// Probability threshold.
    pub probability: f32,
    /// Consecutive ticks.
    pub steps: u32,
    /// Fraction of flights misclassified.
    pub error: f64,
    /// Mean detection time over correct detections, s.
    pub mean_detection_s: f64,
}

/// The lowest drift of the sum grid ([`RuleGrid::sum_grid`]).
pub const SUM_DRIFT_FROM: f32 = 0.2;
/// The highest drift of the sum grid.
pub const SUM_DRIFT_TO: f32 = 0.7;

/// The paper's grid: probability 0.400..0.900 step 0.025, persistence 2..12 ticks.
pub fn paper_grid() -> (Vec<f32>, Vec<u32>) {
    rule_grid(PAPER_GRID_FROM)
}

/// The lowest probability threshold of the paper's grid.
pub const PAPER_GRID_FROM: f32 = 0.4;

/// The paper's grid widened (or narrowed) to start at probability `from`: `from`, `from +
/// 0.025`, ... up to 0.900, persistence 2..12 ticks. Below 0.400 a class's probability need not
/// be the largest to fire; the rule still alerts the class that leads among those firing.
pub fn rule_grid(from: f32) -> (Vec<f32>, Vec<u32>) {
    let n = ((0.9 - from) / 0.025 + 1e-3).floor().max(0.0) as usize;
    (
        (0..=n).map(|k| from + 0.025 * k as f32).collect(),
        (2..=12).collect(),
    )
}

/// Search the grid on scored validation flights: the lowest error wins; ties go to the
/// shortest persistence (the paper), then to the lowest mean detection time (stable where the
/// error surface is flat, as REPRODUCTION.md found), then to the lower probability.
pub fn search_thresholds(
    flights: &[LabeledFlight],
    traces: &[Trace],
    n_classes: usize,
    probabilities: &[f32],
    steps: &[u32],
) -> (Rule, Vec<GridPoint>) {
    let mut grid = Vec::new();
    for &s in steps {
        for &p in probabilities {
            let rule = Rule::new(p, s);
            let mut wrong = 0usize;
            let mut det = Vec::new();
            for (lf, tr) in flights.iter().zip(traces) {
                let o = outcome(&rule, lf, tr, n_classes);
                if correct(lf, &o) {
                    if let (true, Some(t)) = (lf.class != DamageCase::Nominal, o.alert_s) {
                        det.push(t - lf.onset_s);
                    }
                } else {
                    wrong += 1;
                }
            }
            grid.push(GridPoint {
                probability: p,
                steps: s,
                error: wrong as f64 / flights.len().max(1) as f64,
                mean_detection_s: if det.is_empty() {
                    f64::INFINITY
                } else {
                    det.iter().sum::<f64>() / det.len() as f64
                },
            });
        }
    }
    let best = grid
        .iter()
        .min_by(|a, b| {
            a.error
                .total_cmp(&b.error)
                .then(a.steps.cmp(&b.steps))
                .then(a.mean_detection_s.total_cmp(&b.mean_detection_s))
                .then(a.probability.total_cmp(&b.probability))
        })
        .copied();
    let rule = best.map_or(Rule::new(0.575, 2), |g| Rule::new(g.probability, g.steps));
    (rule, grid)
}

/// What [`search_rule_within_budget`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct BudgetedRule {
    /// The rule.
    pub rule: Rule,
    /// Its fraction of validation flights misclassified.
    pub validation_error: f64,
    /// Its mean detection time over the validation flights it detects correctly, s.
    pub mean_detection_s: f64,
    /// The false alarms it gives on the nominal flights of the budget.
    pub nominal_false_alarms: usize,
    /// The same grid's best rule for every class alike, when a class is held to its own.
    pub shared: Option<(Rule, f64, usize)>,
    /// The margin the rule keeps to its budget ([`RuleMargin`]): the rule with each class's
    /// threshold or drift lowered by this much keeps within the budget too.
    pub margin: f32,
    /// With [`RuleMargin::HeldOut`], each margin tried, in order, and the false alarms its
    /// rule gave on the half of the nominal flights it was not searched on (each half in turn).
    pub margin_checks: Vec<MarginCheck>,
}

/// How far inside its false-alarm budget a budgeted search's rule must keep. A search that
/// takes the most lenient rule within the budget takes one at its edge: the grid's next more
/// lenient rule false-alarms there, and a rule that just keeps within the budget on the hours
/// searched is likely to exceed it on the next as many. A margin admits a rule only if the
/// rule with every class's threshold or drift lowered by the margin (to the grid's nearest
/// level at or below it) keeps within the budget too.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RuleMargin {
    /// This margin (0: the rule alone keeps within the budget).
    Fixed(f32),
    /// The smallest of [`HELD_OUT_MARGINS`] whose rule, searched on one half of the nominal
    /// flights (every other flight) within half the budget, keeps within the rest of it on the
    /// other half, both ways round; the rule is then searched on all of them with that margin.
    HeldOut,
}

/// The margins [`RuleMargin::HeldOut`] tries, smallest first.
pub const HELD_OUT_MARGINS: [f32; 9] = [0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2];

/// One margin [`RuleMargin::HeldOut`] tried.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MarginCheck {
    /// The margin.
    pub margin: f32,
    /// False alarms of the rule searched on the even-numbered nominal flights, on the odd
    /// ones, and of the rule searched on the odd, on the even (`None`: no rule of the grid
    /// kept within the budget on the half searched).
    pub held_out_alarms: [Option<usize>; 2],
}

/// The rules a budgeted search ([`search_rule_within_budget`]) chooses from, as cells: every
/// streak of the threshold and persistence grid (persistence outermost), then every sum
/// ([`SumRule`]) of the drift and limit grid (drift outermost), if any.
#[derive(Debug, Clone, PartialEq)]
pub struct RuleGrid {
    /// Streak thresholds.
    pub probabilities: Vec<f32>,
    /// Streak persistences, ticks.
    pub steps: Vec<u32>,
    /// Sum drifts (none: no sums).
    pub drifts: Vec<f32>,
    /// Sum limits.
    pub limits: Vec<f32>,
}

/// A cell of a [`RuleGrid`].
#[derive(Debug, Clone, Copy, PartialEq)]
enum Cell {
    Streak(f32, u32),
    Sum(SumRule),
}

impl RuleGrid {
    /// Streaks only: `probabilities` x `steps`.
    pub fn streaks(probabilities: &[f32], steps: &[u32]) -> RuleGrid {
        RuleGrid {
            probabilities: probabilities.to_vec(),
            steps: steps.to_vec(),
            drifts: Vec::new(),
            limits: Vec::new(),
        }
    }

    /// This grid with the sums of `drifts` x `limits` too.
    #[must_use]
    pub fn with_sums(mut self, drifts: &[f32], limits: &[f32]) -> RuleGrid {
        self.drifts = drifts.to_vec();
        self.limits = limits.to_vec();
        self
    }

    /// The sum grid `train --rule-sums` searches: drift `from` to 0.70 by 0.05 (from
    /// [`SUM_DRIFT_FROM`], 0.20, unless `train --rule-sum-drift-from` raises it), limit 0.1
    /// to 6. A `from` off the 0.05 steps starts the steps there; one outside 0.20-0.70 is taken
    /// to the nearer end.
    pub fn sum_grid(from: f32) -> (Vec<f32>, Vec<f32>) {
        let from = from.clamp(SUM_DRIFT_FROM, SUM_DRIFT_TO);
        let n = ((SUM_DRIFT_TO - from) / 0.05 + 1e-3).floor() as usize;
        (
            (0..=n).map(|k| from + 0.05 * k as f32).collect(),
            vec![0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0],
        )
    }

    fn n_streaks(&self) -> usize {
        self.probabilities.len() * self.steps.len()
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.n_streaks() + self.drifts.len() * self.limits.len()
    }

    /// Whether the grid has no cell.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn cell(&self, c: usize) -> Cell {
        let np = self.probabilities.len();
        if c < self.n_streaks() {
            Cell::Streak(self.probabilities[c % np], self.steps[c / np])
        } else {
            let c = c - self.n_streaks();
            let nl = self.limits.len();
            Cell::Sum(SumRule {
                drift: self.drifts[c / nl],
                limit: self.limits[c % nl],
            })
        }
    }

    /// The fewest ticks cell `c` can fire in (a streak's persistence; a sum's limit over
    /// `1 - drift`, at probability 1), the search's first tie-break.
    fn fewest_ticks(&self, c: usize) -> f64 {
        match self.cell(c) {
            Cell::Streak(_, s) => f64::from(s),
            Cell::Sum(u) => (f64::from(u.limit) / (1.0 - f64::from(u.drift))).ceil(),
        }
    }

    /// The cell's threshold or drift, the last tie-break.
    fn level(&self, c: usize) -> f32 {
        match self.cell(c) {
            Cell::Streak(p, _) => p,
            Cell::Sum(u) => u.drift,
        }
    }

    /// For each cell, the cell `margin` more lenient: the same persistence or limit, at the
    /// grid's highest threshold or drift at or below the cell's less `margin` (`None`: the grid
    /// has none that low). Every alert of a cell is an alert of its lenient cell.
    fn lenient(&self, margin: f32) -> Vec<Option<usize>> {
        // The index of the highest level at or below `to` (levels ascending or not).
        let below = |levels: &[f32], to: f32| {
            levels
                .iter()
                .enumerate()
                .filter(|(_, l)| **l <= to + 1e-4)
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map(|(i, _)| i)
        };
        let np = self.probabilities.len();
        let nl = self.limits.len();
        (0..self.len())
            .map(|c| {
                if c < self.n_streaks() {
                    let (pi, si) = (c % np, c / np);
                    below(&self.probabilities, self.probabilities[pi] - margin).map(|p| si * np + p)
                } else {
                    let c = c - self.n_streaks();
                    let (di, li) = (c / nl, c % nl);
                    below(&self.drifts, self.drifts[di] - margin)
                        .map(|d| self.n_streaks() + d * nl + li)
                }
            })
            .collect()
    }
}

/// For one flight's trace, the first tick at which each damage class fires under each cell of
/// a [`RuleGrid`] (a streak reaching its persistence, a sum its limit), within the time
/// [`outcome`] searches (`u32::MAX`: never); indexed `[class][cell]`, flattened.
struct FirstFire {
    first: Vec<u32>,
    t_s: Vec<f64>,
    proba: Vec<f32>,
}

impl FirstFire {
    /// The table of `lf`'s trace, searched as [`outcome`] searches it.
    fn of(lf: &LabeledFlight, tr: &Trace, nc: usize, grid: &RuleGrid) -> Self {
        let limit_s = if lf.class == DamageCase::Nominal {
            f64::INFINITY
        } else {
            lf.onset_s + SEARCH_AFTER_ONSET_S
        };
        FirstFire::until(limit_s, tr, nc, grid)
    }

    /// The table of the ticks of `tr` up to `limit_s`.
    fn until(limit_s: f64, tr: &Trace, nc: usize, grid: &RuleGrid) -> Self {
        let (np, ns, nl) = (
            grid.probabilities.len(),
            grid.steps.len(),
            grid.limits.len(),
        );
        let n_cells = grid.len();
        let ticks = tr
            .t_s
            .iter()
            .take_while(|&&t| t <= limit_s + 1e-9)
            .count()
            .min(tr.proba.len() / nc.max(1));
        let mut first = vec![u32::MAX; nc * n_cells];
        for k in 1..nc {
            let class = &mut first[k * n_cells..][..n_cells];
            for (pi, &th) in grid.probabilities.iter().enumerate() {
                let mut streak = 0u32;
                for (i, row) in tr.proba.chunks_exact(nc).take(ticks).enumerate() {
                    streak = if row[k] > th { streak + 1 } else { 0 };
                    for (si, &st) in grid.steps.iter().enumerate() {
                        let cell = &mut class[si * np + pi];
                        if streak == st && *cell == u32::MAX {
                            *cell = i as u32;
                        }
                    }
                }
            }
            for (di, &drift) in grid.drifts.iter().enumerate() {
                let cells = &mut class[np * ns + di * nl..][..nl];
                let mut sum = 0.0f32;
                for (i, row) in tr.proba.chunks_exact(nc).take(ticks).enumerate() {
                    sum = sum_step(sum, row[k], drift);
                    for (cell, &limit) in cells.iter_mut().zip(&grid.limits) {
                        if sum >= limit && *cell == u32::MAX {
                            *cell = i as u32;
                        }
                    }
                }
            }
        }
        FirstFire {
            first,
            t_s: tr.t_s[..ticks].to_vec(),
            proba: tr.proba[..ticks * nc].to_vec(),
        }
    }

    /// The class and time of the first alert under the rule given as grid cells per class
    /// (`cells[k]`), as [`RuleState::update`] fires it: the earliest tick, and at one tick
    /// the most probable class (the lowest index on a tie).
    fn fire(&self, cells: &[usize], n_cells: usize) -> Option<(usize, f64)> {
        let nc = cells.len();
        let mut best: Option<(u32, usize)> = None;
        for (k, &c) in cells.iter().enumerate().skip(1) {
            let i = self.first[k * n_cells + c];
            if i == u32::MAX {
                continue;
            }
            let p = |i: u32, k: usize| self.proba[i as usize * nc + k];
            if best.is_none_or(|(bi, bk)| i < bi || (i == bi && p(i, k) > p(bi, bk))) {
                best = Some((i, k));
            }
        }
        best.map(|(i, k)| (k, self.t_s[i as usize]))
    }
}

/// The long nominal flights of a rule's false-alarm budget, kept only as what the search needs
/// of them: for each flight, damage class and cell of the grid, whether the class ever fires
/// under it. Filled a part of the flights at a time ([`NominalFires::add`]), so hundreds of
/// hours need not be held at once.
#[derive(Debug, Clone)]
pub struct NominalFires {
    n_classes: usize,
    grid: RuleGrid,
    /// Per flight, `[class][cell]` flattened: the class fires under the cell.
    fires: Vec<Vec<bool>>,
}

impl NominalFires {
    /// None yet, for this grid.
    pub fn new(n_classes: usize, grid: &RuleGrid) -> NominalFires {
        NominalFires {
            n_classes,
            grid: grid.clone(),
            fires: Vec::new(),
        }
    }

    /// Add nominal flights' traces (every alert on them is a false alarm).
    pub fn add(&mut self, traces: &[Trace]) {
        let nc = self.n_classes;
        let more: Vec<Vec<bool>> = traces
            .par_iter()
            .map(|tr| {
                let ff = FirstFire::until(f64::INFINITY, tr, nc, &self.grid);
                ff.first.iter().map(|&i| i != u32::MAX).collect()
            })
            .collect();
        self.fires.extend(more);
    }

    /// Nominal flights added.
    pub fn len(&self) -> usize {
        self.fires.len()
    }

    /// Whether none was added.
    pub fn is_empty(&self) -> bool {
        self.fires.is_empty()
    }

    /// Flights on which the rule `cells` fires.
    fn alarms(&self, cells: &[usize]) -> usize {
        self.alarms_in(cells, Half::All)
    }

    /// Flights of `half` on which the rule `cells` fires.
    fn alarms_in(&self, cells: &[usize], half: Half) -> usize {
        let n = self.grid.len();
        self.fires
            .iter()
            .enumerate()
            .filter(|(i, _)| half.holds(*i))
            .filter(|(_, f)| cells.iter().enumerate().skip(1).any(|(k, &c)| f[k * n + c]))
            .count()
    }
}

/// The nominal flights a budgeted search counts alarms on.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Half {
    All,
    Even,
    Odd,
}

impl Half {
    fn holds(self, i: usize) -> bool {
        match self {
            Half::All => true,
            Half::Even => i.is_multiple_of(2),
            Half::Odd => !i.is_multiple_of(2),
        }
    }
}

/// The false-alarm budgets of a held-out search within `budget` ([`RuleMargin::HeldOut`]):
/// half of it, rounded down, on the half of the nominal flights searched, and the rest on the
/// other half.
pub fn held_out_budgets(budget: usize) -> (usize, usize) {
    (budget / 2, budget - budget / 2)
}

/// Errors, detection-time sum and detections of the rule `cells` (of a grid of `n_cells`)
/// over `flights`.
fn budget_score(
    flights: &[(&LabeledFlight, FirstFire)],
    n_cells: usize,
    cells: &[usize],
) -> (usize, f64, usize) {
    let (mut wrong, mut det, mut n) = (0, 0.0, 0);
    for (lf, ff) in flights {
        match ff.fire(cells, n_cells) {
            None if lf.class == DamageCase::Nominal => {}
            None => wrong += 1,
            Some((k, t)) => {
                let false_alarm = lf.class == DamageCase::Nominal || t <= lf.onset_s + 1e-9;
                if false_alarm || k != lf.class.index() {
                    wrong += 1;
                } else {
                    det += t - lf.onset_s;
                    n += 1;
                }
            }
        }
    }
    (wrong, det, n)
}

/// The rule of the grid of `nominal` with the fewest misclassified validation flights among
/// those that give at most `budget` false alarms on its long nominal flights (every alert there
/// is one), keeping the `margin` to that budget ([`RuleMargin`]); ties go to the shorter mean
/// detection time. The rule shared by every class is searched first (ties as
/// [`search_thresholds`]); with `per_class`, each damage class's own threshold and persistence
/// are then searched in turn, class by class, until none improves. `None` when no rule of the
/// grid keeps within the budget with the margin (with [`RuleMargin::HeldOut`]: when none of
/// its margins holds on the held-out halves).
pub fn search_rule_within_budget(
    validation: (&[LabeledFlight], &[Trace]),
    nominal: &NominalFires,
    budget: usize,
    per_class: bool,
    margin: RuleMargin,
) -> Option<BudgetedRule> {
    let (n_classes, grid) = (nominal.n_classes, &nominal.grid);
    if grid.is_empty() || n_classes < 2 {
        return None;
    }
    let table = |lf: &LabeledFlight, tr: &Trace| FirstFire::of(lf, tr, n_classes, grid);
    let flights: Vec<(&LabeledFlight, FirstFire)> = validation
        .0
        .par_iter()
        .zip(validation.1)
        .map(|(lf, tr)| (lf, table(lf, tr)))
        .collect();
    let search = |half: Half, budget: usize, margin: f32| {
        search_cells(
            &flights,
            nominal,
            half,
            budget,
            per_class,
            &grid.lenient(margin),
        )
    };
    let (margin, margin_checks) = match margin {
        RuleMargin::Fixed(m) => (m, Vec::new()),
        RuleMargin::HeldOut => {
            let (searched, rest) = held_out_budgets(budget);
            let mut checks = Vec::new();
            let mut chosen = None;
            for &m in &HELD_OUT_MARGINS {
                let held_out = [(Half::Even, Half::Odd), (Half::Odd, Half::Even)].map(
                    |(searched_on, checked_on)| {
                        search(searched_on, searched, m)
                            .map(|(_, cells, _, _)| nominal.alarms_in(&cells, checked_on))
                    },
                );
                checks.push(MarginCheck {
                    margin: m,
                    held_out_alarms: held_out,
                });
                if held_out.iter().all(|a| a.is_some_and(|a| a <= rest)) {
                    chosen = Some(m);
                    break;
                }
                if held_out.iter().any(Option::is_none) {
                    // A larger margin admits no more rules than this one.
                    break;
                }
            }
            (chosen?, checks)
        }
    };
    let (cur, cells, shared_score, shared_cells) = search(Half::All, budget, margin)?;
    let nf = flights.len().max(1) as f64;
    let to_rule = |cells: &[usize]| grid_rule(grid, cells);
    let rule = to_rule(&cells);
    Some(BudgetedRule {
        rule,
        validation_error: cur.0 as f64 / nf,
        mean_detection_s: cur.1,
        nominal_false_alarms: nominal.alarms(&cells),
        shared: rule.is_per_class().then(|| {
            (
                to_rule(&shared_cells),
                shared_score.0 as f64 / nf,
                nominal.alarms(&shared_cells),
            )
        }),
        margin,
        margin_checks,
    })
}

/// (errors, mean detection) of a rule.
type Score = (usize, f64);

/// The search of [`search_rule_within_budget`] on one `half` of the nominal flights, a rule
/// admitted when its `lenient` cells ([`RuleGrid::lenient`]) keep within `budget` there: the
/// rule's score and cells, and the shared rule's.
fn search_cells(
    flights: &[(&LabeledFlight, FirstFire)],
    nominal: &NominalFires,
    half: Half,
    budget: usize,
    per_class: bool,
    lenient: &[Option<usize>],
) -> Option<(Score, Vec<usize>, Score, Vec<usize>)> {
    let (n_classes, grid) = (nominal.n_classes, &nominal.grid);
    let n_cells = grid.len();
    let admitted = |cells: &[usize]| -> bool {
        let mut l = Vec::with_capacity(cells.len());
        for (k, &c) in cells.iter().enumerate() {
            // The nominal class's cell is never read.
            match (k, lenient[c]) {
                (0, _) => l.push(c),
                (_, Some(m)) => l.push(m),
                (_, None) => return false,
            }
        }
        nominal.alarms_in(&l, half) <= budget
    };
    let score = |cells: &[usize]| -> Option<Score> {
        if !admitted(cells) {
            return None;
        }
        let (wrong, det, n) = budget_score(flights, n_cells, cells);
        Some((
            wrong,
            if n == 0 {
                f64::INFINITY
            } else {
                det / n as f64
            },
        ))
    };
    // (errors, mean detection) and the grid cell of each class.
    let mut best: Option<(Score, Vec<usize>)> = None;
    for c in 0..n_cells {
        let cells = vec![c; n_classes];
        if let Some(o) = score(&cells) {
            let better = best.as_ref().is_none_or(|(b, bc)| {
                o.0.cmp(&b.0)
                    .then(grid.fewest_ticks(c).total_cmp(&grid.fewest_ticks(bc[0])))
                    .then(o.1.total_cmp(&b.1))
                    .then(grid.level(c).total_cmp(&grid.level(bc[0])))
                    .is_lt()
            });
            if better {
                best = Some((o, cells));
            }
        }
    }
    let (shared_score, shared_cells) = best?;
    let (mut cur, mut cells) = (shared_score, shared_cells.clone());
    if per_class {
        let mut improved = true;
        while improved {
            improved = false;
            for k in 1..n_classes {
                for cell in 0..n_cells {
                    let mut c = cells.clone();
                    c[k] = cell;
                    if let Some(o) = score(&c)
                        && (o.0 < cur.0 || (o.0 == cur.0 && o.1 < cur.1 - 1e-12))
                    {
                        (cur, cells, improved) = (o, c, true);
                    }
                }
            }
        }
    }
    Some((cur, cells, shared_score, shared_cells))
}

/// The rule of grid cells per class: the damage classes' most common cell is the shared rule
/// (the first on a tie), and each class that differs from it is held to its own.
fn grid_rule(grid: &RuleGrid, cells: &[usize]) -> Rule {
    let damage = &cells[1.min(cells.len() - 1)..];
    let count = |c: &usize| damage.iter().filter(|d| *d == c).count();
    let shared = damage.iter().fold(
        damage[0],
        |best, c| if count(c) > count(&best) { *c } else { best },
    );
    let mut r = match grid.cell(shared) {
        Cell::Streak(p, s) => Rule::new(p, s),
        Cell::Sum(u) => Rule::summing(u.drift, u.limit),
    };
    for (k, &c) in cells.iter().enumerate().skip(1) {
        if c != shared {
            r = match grid.cell(c) {
                Cell::Streak(p, s) => r.with_class(k, p, s),
                Cell::Sum(u) => r.with_class_sum(k, u.drift, u.limit),
            };
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::DesignPoint;
    use crate::telemetry::Flight;

    fn flight(class: DamageCase) -> LabeledFlight {
        LabeledFlight {
            class,
            onset_s: 5.0,
            design: DesignPoint::nominal(),
            segment: None,
            flight: Flight {
                rate_hz: 200.0,
                t0_s: 0.0,
                samples: vec![],
            },
        }
    }

    /// A trace whose true-class probability ramps from 0.3 by `slope` per tick after onset,
    /// with a one-tick decoy spike of another class at `spike` probability.
    fn ramp(class: DamageCase, slope: f32, spike: f32) -> Trace {
        let mut t_s = Vec::new();
        let mut proba = Vec::new();
        for k in 0..61 {
            let t = 5.0 + 0.05 * k as f64;
            let mut row = [0.0f32; 6];
            let p = if class == DamageCase::Nominal {
                0.0
            } else {
                (0.3 + slope * k as f32).min(1.0)
            };
            row[class.index().max(1)] = if class == DamageCase::Nominal { 0.0 } else { p };
            if k == 3 {
                row[5 - (class.index() % 2)] = spike;
            }
            row[0] = 1.0 - row.iter().skip(1).sum::<f32>().min(1.0);
            t_s.push(t);
            proba.extend_from_slice(&row);
        }
        Trace {
            t_s,
            proba,
            compute_us: vec![],
            alert: None,
            envelope: vec![],
            flagged: vec![],
            member: vec![],
            implied_weight_lb: vec![],
        }
    }

    /// Five flights of every class (onset 5 s), each with the trace `trace` gives its class.
    fn five_of_each(trace: impl Fn(DamageCase) -> Trace) -> (Vec<LabeledFlight>, Vec<Trace>) {
        DamageCase::ALL
            .iter()
            .flat_map(|&c| std::iter::repeat_n(c, 5))
            .map(|c| (flight(c), trace(c)))
            .unzip()
    }

    /// A trace of these rows, one tick every 0.05 s from `t0`.
    fn rows(t0: f64, rows: &[[f32; 6]]) -> Trace {
        Trace {
            t_s: (0..rows.len()).map(|k| t0 + 0.05 * k as f64).collect(),
            proba: rows.iter().flatten().copied().collect(),
            compute_us: vec![],
            alert: None,
            envelope: vec![],
            flagged: vec![],
            member: vec![],
            implied_weight_lb: vec![],
        }
    }

    #[test]
    fn a_gated_trace_is_decided_by_each_ticks_members_rule_and_a_change_restarts_the_streak() {
        let lf = flight(DamageCase::Rudder);
        let row = [0.55f32, 0.0, 0.0, 0.0, 0.45, 0.0];
        let mut tr = rows(5.05, &[row; 10]);
        let calm = Rule::parse("0.5:2").unwrap();
        let rough = Rule::parse("0.4:2").unwrap();
        // Rough for one tick, calm, then rough for good: the streak of two starts at tick 5.
        tr.member = vec![0, 0, 0, 1, 0, 1, 1, 1, 1, 1];
        let o = outcome_with(&[calm, rough], &lf, &tr, 6, 2.0);
        assert_eq!(o.predicted, DamageCase::Rudder);
        assert!(
            (o.alert_s.unwrap() - (5.05 + 0.05 * 6.0)).abs() < 1e-9,
            "{o:?}"
        );
        // The calm rule alone never fires; the rough alone at the second tick.
        assert_eq!(outcome_within(&calm, &lf, &tr, 6, 2.0).alert_s, None);
        tr.member.clear();
        let o = outcome_with(&[rough], &lf, &tr, 6, 2.0);
        assert!((o.alert_s.unwrap() - 5.10).abs() < 1e-9, "{o:?}");
        // The metrics give the rough member's rule and its share.
        tr.member = vec![0, 0, 0, 1, 0, 1, 1, 1, 1, 1];
        let m = metrics_with(&[calm, rough], &[lf], &[tr], 6, 2.0);
        let g = m.gate.unwrap();
        assert_eq!(g.rough_thresholds.probability as f32, 0.4);
        assert!((g.rough_ticks - 0.6).abs() < 1e-12);
        assert_eq!((g.switches, g.damaged_flights_rough), (3, 1.0));
    }

    #[test]
    fn the_detection_curve_counts_each_flights_first_alert_by_its_time_and_stops_where_a_flight_ends()
     {
        // Onset at 5 s; rows from 5.05 s every 0.05 s. Rudder flights: one told at its 6th tick
        // (0.30 s after the onset), one called the tail at its 20th (1.00 s), one never told.
        // A wing flight alarms before its onset, so it is in neither curve.
        let rudder = [0.2f32, 0.0, 0.0, 0.0, 0.8, 0.0];
        let tail = [0.2f32, 0.0, 0.0, 0.0, 0.0, 0.8];
        let quiet = [0.9f32, 0.0, 0.0, 0.0, 0.1, 0.0];
        let from = |k: usize, hot: [f32; 6]| {
            let mut r = vec![quiet; 60];
            for row in &mut r[k - 1..] {
                *row = hot;
            }
            r
        };
        let rule = Rule::new(0.5, 2);
        let early = vec![[0.2f32, 0.8, 0.0, 0.0, 0.0, 0.0]; 70];
        let flights = vec![
            flight(DamageCase::Rudder),
            flight(DamageCase::Rudder),
            flight(DamageCase::Rudder),
            flight(DamageCase::Wing),
        ];
        let traces = vec![
            rows(5.05, &from(5, rudder)),
            rows(5.05, &from(19, tail)),
            rows(5.05, &vec![quiet; 60]),
            rows(4.0, &early),
        ];
        let m = metrics_within(&rule, &flights, &traces, 6, 2.0);
        let c = &m.detection_curve;
        assert_eq!(c.step_s, 0.1);
        // The wing flight's trace ends 2.45 s after its onset, the rudder's 3.0 s: the horizon
        // (2 s) comes first.
        assert!((c.until_s - 2.0).abs() < 1e-9, "{c:?}");
        assert_eq!(c.correct["rudder"].len(), 20);
        let third = 1.0 / 3.0;
        assert_eq!(c.correct_by("rudder", 0.2), Some(0.0));
        assert_eq!(c.correct_by("rudder", 0.3), Some(third));
        assert_eq!(c.correct_by("rudder", 2.0), Some(third));
        assert_eq!(c.misclassified_by("rudder", 0.9), Some(0.0));
        assert_eq!(c.misclassified_by("rudder", 1.0), Some(third));
        assert_eq!(c.correct_by("rudder", 0.0), Some(0.0));
        assert_eq!(c.correct_by("rudder", 2.1), None);
        assert_eq!(c.correct_by("wing", 2.0), Some(0.0));
        assert_eq!(c.misclassified_by("wing", 2.0), Some(0.0));
        // At the horizon the curve is the detections the metrics count.
        assert_eq!(m.detection_time_s["rudder"].n, 1);
        assert_eq!(m.false_alarms, 1);
        // A longer horizon runs to where the shortest flight ends after its onset.
        let m = metrics_within(&rule, &flights, &traces, 6, 10.0);
        assert!(
            (m.detection_curve.until_s - 2.4).abs() < 1e-9,
            "{:?}",
            m.detection_curve
        );
        // Its printed summary gives the marks the curve reaches.
        let text = m.to_string();
        assert!(
            text.contains("told by 0.3 / 0.5 / 1 / 2 s after onset:"),
            "{text}"
        );
        assert!(text.contains("rudder 0.33 / 0.33 / 0.33 / 0.33"), "{text}");
    }

    #[test]
    fn a_longer_horizon_counts_a_late_detection_the_papers_two_seconds_miss() {
        // Rudder damage at 5 s, its probability above the rule 3 s later.
        let lf = flight(DamageCase::Rudder);
        let mut r = vec![[0.9f32, 0.0, 0.0, 0.0, 0.1, 0.0]; 160];
        for row in &mut r[60..] {
            *row = [0.2, 0.0, 0.0, 0.0, 0.8, 0.0];
        }
        let tr = rows(5.0, &r);
        let rule = Rule::new(0.5, 2);
        let (flights, traces) = (vec![lf], vec![tr]);
        let m = metrics(&rule, &flights, &traces, 6);
        assert_eq!((m.accuracy, m.false_negatives, m.horizon_s), (0.0, 1, 2.0));
        let m = metrics_within(&rule, &flights, &traces, 6, 4.0);
        assert_eq!((m.accuracy, m.false_negatives, m.horizon_s), (1.0, 0, 4.0));
        assert!(
            (m.detection_time_s["rudder"].mean - 3.05).abs() < 1e-9,
            "{m}"
        );
        assert!(
            m.to_string()
                .contains("alerts searched up to 4 s after the onset"),
            "{m}"
        );
    }

    /// The widened grid keeps the paper's step and end, and the paper's grid is itself.
    #[test]
    fn the_rule_grid_starts_where_it_is_asked_and_ends_at_the_papers_end() {
        // The paper's grid: the very values it had before it could start elsewhere.
        let (p, s) = paper_grid();
        let paper: Vec<f32> = (0..=20).map(|k| 0.4 + 0.025 * k as f32).collect();
        assert_eq!((p, s), (paper, (2..=12).collect::<Vec<u32>>()));
        let (w, _) = rule_grid(0.25);
        assert_eq!(w.len(), 27);
        assert_eq!(w[0], 0.25);
        assert!((w[26] - 0.9).abs() < 1e-6 && (w[6] - 0.4).abs() < 1e-6);
        assert_eq!(rule_grid(0.9).0.len(), 1);
    }

    #[test]
    fn the_budget_search_fires_as_the_rule_does() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let probs = [0.4f32, 0.5, 0.6, 0.7];
        let steps = [1u32, 2, 3, 5];
        let mut flights = Vec::new();
        let mut traces = Vec::new();
        for i in 0..60 {
            let mut lf = flight(DamageCase::ALL[i % 6]);
            lf.onset_s = 5.0 + 0.05 * rng.random_range(0..40) as f64;
            // Probabilities from a coarse set, so ties between classes at one tick happen.
            let r: Vec<[f32; 6]> = (0..120)
                .map(|_| {
                    std::array::from_fn(|_| [0.1, 0.45, 0.55, 0.65, 0.8][rng.random_range(0..5)])
                })
                .collect();
            traces.push(rows(5.0, &r));
            flights.push(lf);
        }
        // Streaks and sums: 16 streak cells, then 3 x 3 sums.
        let grid = RuleGrid::streaks(&probs, &steps).with_sums(&[0.3, 0.45, 0.6], &[0.1, 0.5, 2.0]);
        assert_eq!(grid.len(), 25);
        let tables: Vec<FirstFire> = flights
            .iter()
            .zip(&traces)
            .map(|(lf, tr)| FirstFire::of(lf, tr, 6, &grid))
            .collect();
        for n in 0..300 {
            // Half the rules with sums among their classes, half streaks only.
            let top = if n % 2 == 0 { grid.len() } else { 16 };
            let cells: Vec<usize> = (0..6).map(|_| rng.random_range(0..top)).collect();
            let mut rule = Rule::new(0.5, 2);
            for (k, &c) in cells.iter().enumerate().skip(1) {
                rule = match grid.cell(c) {
                    Cell::Streak(p, s) => rule.with_class(k, p, s),
                    Cell::Sum(u) => rule.with_class_sum(k, u.drift, u.limit),
                };
            }
            for ((lf, tr), ff) in flights.iter().zip(&traces).zip(&tables) {
                let o = outcome(&rule, lf, tr, 6);
                let got = ff.fire(&cells, grid.len());
                assert_eq!(got.map(|g| g.1), o.alert_s, "{rule}");
                if let Some((k, _)) = got {
                    assert_eq!(DamageCase::ALL[k], o.predicted, "{rule}");
                }
            }
        }
    }

    #[test]
    fn the_budget_search_holds_a_noisy_class_to_its_own_threshold() {
        // Validation: every damaged class's probability jumps to 0.65 after the onset, except
        // the rudder's, which rises to 0.55 only. The long nominal flights hold a wing
        // probability of 0.58 for eight ticks: any wing threshold under 0.6 false-alarms
        // there.
        let after = |k: usize, p: f32| -> Trace {
            let mut r = vec![[0.9, 0.0, 0.0, 0.0, 0.0, 0.0]; 20];
            let mut row = [0.0f32; 6];
            row[k] = p;
            row[0] = 1.0 - p;
            r.extend(std::iter::repeat_n(row, 40));
            rows(4.0, &r)
        };
        let (flights, traces) = five_of_each(|c| match c {
            DamageCase::Nominal => after(0, 0.0),
            DamageCase::Rudder => after(c.index(), 0.55),
            _ => after(c.index(), 0.65),
        });
        let mut nominal_traces = Vec::new();
        for _ in 0..4 {
            let mut r = vec![[0.9, 0.05, 0.0, 0.0, 0.05, 0.0]; 200];
            for row in &mut r[100..108] {
                *row = [0.42, 0.58, 0.0, 0.0, 0.0, 0.0];
            }
            nominal_traces.push(rows(5.0, &r));
        }
        let probs = [0.4f32, 0.5, 0.6];
        let steps = [2u32, 3];
        // Without the budget the lowest threshold is error-free on validation.
        let (plain, _) = search_thresholds(&flights, &traces, 6, &probs, &steps);
        assert_eq!(plain, Rule::new(0.4, 2));
        let v = (&flights[..], &traces[..]);
        // Added in two parts, as training adds them.
        let mut n = NominalFires::new(6, &RuleGrid::streaks(&probs, &steps));
        n.add(&nominal_traces[..1]);
        n.add(&nominal_traces[1..]);
        assert_eq!(n.len(), 4);
        // One shared rule within no false alarm must rise above 0.58 and loses the rudder.
        let shared = search_rule_within_budget(v, &n, 0, false, RuleMargin::Fixed(0.0)).unwrap();
        assert_eq!(shared.rule, Rule::new(0.6, 2));
        assert!((shared.validation_error - 5.0 / 30.0).abs() < 1e-12);
        assert_eq!(shared.nominal_false_alarms, 0);
        assert_eq!(shared.shared, None);
        // Per class, the wing stays held above 0.58 while the rudder comes down to its 0.55,
        // and nothing is lost; a change that gains nothing is not made.
        let own = search_rule_within_budget(v, &n, 0, true, RuleMargin::Fixed(0.0)).unwrap();
        assert_eq!(own.validation_error, 0.0);
        assert_eq!(own.nominal_false_alarms, 0);
        assert_eq!(
            own.rule.for_class(1),
            ClassRule {
                probability: 0.6,
                steps: 2
            }
        );
        assert_eq!(
            own.rule.for_class(4),
            ClassRule {
                probability: 0.4,
                steps: 2
            }
        );
        assert_eq!(
            own.rule.for_class(2),
            ClassRule {
                probability: 0.6,
                steps: 2
            }
        );
        // The classes' common value is the shared rule; only the rudder is its own.
        assert_eq!(own.rule.spec(), "0.6:2,rudder=0.4:2");
        assert_eq!(own.shared.map(|s| s.0), Some(Rule::new(0.6, 2)));
        // A budget of four false alarms allows the lowest threshold again.
        let loose = search_rule_within_budget(v, &n, 4, true, RuleMargin::Fixed(0.0)).unwrap();
        assert_eq!(loose.rule, Rule::new(0.4, 2));
        assert_eq!(loose.nominal_false_alarms, 4);
        // A grid with no rule within the budget gives none.
        let mut low = NominalFires::new(6, &RuleGrid::streaks(&[0.4], &steps));
        low.add(&nominal_traces);
        assert_eq!(
            search_rule_within_budget(v, &low, 0, true, RuleMargin::Fixed(0.0)),
            None
        );
    }

    #[test]
    fn a_lenient_cell_is_the_grids_nearest_level_at_or_below_the_margin_with_the_same_persistence()
    {
        let grid = RuleGrid::streaks(&[0.4, 0.5, 0.6], &[2, 3]).with_sums(&[0.4, 0.5], &[0.3, 1.0]);
        // Streak cells: (0.4, 2), (0.5, 2), (0.6, 2), (0.4, 3), (0.5, 3), (0.6, 3); then the
        // sums (0.4, 0.3), (0.4, 1.0), (0.5, 0.3), (0.5, 1.0).
        let all: Vec<Option<usize>> = (0..10).map(Some).collect();
        assert_eq!(grid.lenient(0.0), all);
        assert_eq!(
            grid.lenient(0.1),
            [
                None,
                Some(0),
                Some(1),
                None,
                Some(3),
                Some(4),
                None,
                None,
                Some(6),
                Some(7)
            ]
        );
        // A margin between the grid's levels goes to the level below it.
        assert_eq!(grid.lenient(0.15)[2], Some(0));
        assert_eq!(grid.lenient(0.05)[9], Some(7));
        assert_eq!(grid.lenient(0.3)[5], None);
    }

    #[test]
    fn a_margin_keeps_the_rule_off_its_budgets_edge_and_held_out_halves_choose_the_smallest_that_holds()
     {
        // Validation: every damaged class's probability holds at 0.7 after the onset, so every
        // threshold of the grid is error-free and the lowest admitted wins.
        let after = |k: usize| -> Trace {
            let mut r = vec![[0.9, 0.02, 0.02, 0.02, 0.02, 0.02]; 20];
            let mut row = [0.0f32; 6];
            row[k] = if k == 0 { 1.0 } else { 0.7 };
            row[0] += 1.0 - row.iter().sum::<f32>();
            r.extend(std::iter::repeat_n(row, 40));
            rows(4.0, &r)
        };
        let (flights, traces) = five_of_each(|c| after(c.index()));
        let v = (&flights[..], &traces[..]);
        // Four long nominal flights, the wing held for eight ticks at 0.47, 0.52, 0.47 and
        // 0.42: the even-numbered flights reach 0.47, the odd 0.52.
        let nominal_traces: Vec<Trace> = [0.47f32, 0.52, 0.47, 0.42]
            .iter()
            .map(|&p| {
                let mut r = vec![[0.9, 0.05, 0.0, 0.0, 0.05, 0.0]; 200];
                for row in &mut r[100..108] {
                    *row = [1.0 - p, p, 0.0, 0.0, 0.0, 0.0];
                }
                rows(5.0, &r)
            })
            .collect();
        let mut n = NominalFires::new(
            6,
            &RuleGrid::streaks(&[0.4, 0.45, 0.5, 0.55, 0.6, 0.65], &[2]),
        );
        n.add(&nominal_traces);
        let search = |m| search_rule_within_budget(v, &n, 0, false, m).unwrap();
        // Without a margin the rule sits at the edge: 0.5 false-alarms on the 0.52 flight.
        let edge = search(RuleMargin::Fixed(0.0));
        assert_eq!(edge.rule, Rule::new(0.55, 2));
        assert_eq!((edge.margin, edge.margin_checks.len()), (0.0, 0));
        // A margin of 0.05 asks 0.5 to keep within the budget too: it does not, so 0.6.
        let fixed = search(RuleMargin::Fixed(0.05));
        assert_eq!(fixed.rule, Rule::new(0.6, 2));
        assert_eq!(fixed.validation_error, 0.0);
        assert_eq!(fixed.nominal_false_alarms, 0);
        // Held out: with no margin, the even half's rule (0.5) false-alarms on the odd half;
        // with 0.025 (0.45 asked of 0.5, 0.5 of 0.55 and 0.55 of 0.6) both halves' rules
        // (0.55 and 0.6) keep clear of the other's flights, and the rule on all of them is 0.6.
        let held = search(RuleMargin::HeldOut);
        assert_eq!(
            held.margin_checks,
            [
                MarginCheck {
                    margin: 0.0,
                    held_out_alarms: [Some(1), Some(0)]
                },
                MarginCheck {
                    margin: 0.025,
                    held_out_alarms: [Some(0), Some(0)]
                }
            ]
        );
        assert_eq!((held.margin, held.rule), (0.025, Rule::new(0.6, 2)));
        // No margin of the list holds when a half's flights reach every threshold.
        let mut hot = NominalFires::new(6, &RuleGrid::streaks(&[0.4, 0.45], &[2]));
        hot.add(&nominal_traces);
        assert_eq!(
            search_rule_within_budget(v, &hot, 0, false, RuleMargin::HeldOut),
            None
        );
    }

    #[test]
    fn the_sum_grid_starts_at_its_drift_floor() {
        let (d, l) = RuleGrid::sum_grid(SUM_DRIFT_FROM);
        assert_eq!(d.len(), 11);
        assert_eq!(l.len(), 11);
        assert_eq!((d[0], d[10]), (0.2, 0.2 + 0.05 * 10.0));
        let (d, _) = RuleGrid::sum_grid(0.5);
        let want = [0.5, 0.55, 0.6, 0.65, 0.7];
        assert_eq!(d.len(), want.len(), "{d:?}");
        for (a, b) in d.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{d:?}");
        }
        assert_eq!(RuleGrid::sum_grid(0.7).0.len(), 1);
        assert_eq!(RuleGrid::sum_grid(0.0).0.len(), 11);
    }

    #[test]
    fn the_budget_search_holds_a_flickering_class_to_a_sum() {
        // After the onset every damaged class's probability holds at 0.65, except the
        // rudder's, which flickers 0.7, 0.35, 0.7, ...: above 0.4 only every other tick, so no
        // streak of two ticks above 0.4 or higher. The long nominal flights hold the rudder at
        // 0.32 for five ticks (a 0.3 streak false-alarms there) and spike it to 0.75 twice,
        // a tick apart (a sum of 0.3 above a 0.4 or 0.5 drift false-alarms there).
        let after = |k: usize, flicker: bool| -> Trace {
            let mut r = vec![[0.9, 0.0, 0.0, 0.0, 0.1, 0.0]; 20];
            for i in 0..40 {
                let p = if !flicker {
                    0.65
                } else if i % 2 == 0 {
                    0.7
                } else {
                    0.35
                };
                let mut row = [0.0f32; 6];
                row[k] = p;
                row[0] = 1.0 - p;
                r.push(row);
            }
            rows(4.0, &r)
        };
        let (flights, traces) = five_of_each(|c| match c {
            DamageCase::Nominal => after(0, false),
            DamageCase::Rudder => after(c.index(), true),
            _ => after(c.index(), false),
        });
        let mut nominal_traces = Vec::new();
        for _ in 0..4 {
            let mut r = vec![[0.9, 0.0, 0.0, 0.0, 0.1, 0.0]; 200];
            for row in &mut r[100..105] {
                *row = [0.68, 0.0, 0.0, 0.0, 0.32, 0.0];
            }
            r[150] = [0.25, 0.0, 0.0, 0.0, 0.75, 0.0];
            r[151] = [0.7, 0.0, 0.0, 0.0, 0.3, 0.0];
            r[152] = [0.25, 0.0, 0.0, 0.0, 0.75, 0.0];
            nominal_traces.push(rows(5.0, &r));
        }
        let v = (&flights[..], &traces[..]);
        let streaks = RuleGrid::streaks(&[0.3, 0.4, 0.5, 0.6], &[2, 3]);
        let search = |grid: &RuleGrid| {
            let mut n = NominalFires::new(6, grid);
            n.add(&nominal_traces);
            search_rule_within_budget(v, &n, 0, true, RuleMargin::Fixed(0.0)).unwrap()
        };
        // Streaks alone lose the rudder: 5 of 30 flights.
        let plain = search(&streaks);
        assert!(
            (plain.validation_error - 5.0 / 30.0).abs() < 1e-12,
            "{}",
            plain.rule
        );
        assert!(!plain.rule.has_sums());
        // With sums, the rudder (0.25 a pair of ticks above a 0.4 drift) is held to one and
        // told; the nominal excursions (0.35, 0.25, 0.6 above it) stay below its limit of 1.
        let summed = search(&streaks.clone().with_sums(&[0.4, 0.5], &[0.3, 1.0]));
        assert_eq!(summed.validation_error, 0.0, "{}", summed.rule);
        assert_eq!(summed.nominal_false_alarms, 0);
        assert_eq!(
            summed.rule.test_for(4),
            crate::model::rule::ClassTest::Sum(SumRule {
                drift: 0.4,
                limit: 1.0
            })
        );
        assert_eq!(summed.rule.spec(), "0.3:2,rudder=sum:0.4:1");
        // Its alert comes where the sum first reaches 1.0: 0.3, 0.25, 0.55, 0.5, 0.8, 0.75,
        // 1.05 at the seventh tick after the onset.
        let rudder = flights
            .iter()
            .position(|f| f.class == DamageCase::Rudder)
            .unwrap();
        let o = outcome(&summed.rule, &flights[rudder], &traces[rudder], 6);
        assert_eq!(o.predicted, DamageCase::Rudder);
        let t = o.alert_s.unwrap();
        assert!((t - (5.0 + 6.0 * 0.05)).abs() < 1e-9, "{t}");
    }

    #[test]
    fn search_finds_the_known_optimum_on_constructed_traces() {
        // Every flight has a one-tick decoy of another class at 0.95, above every threshold:
        // persistence 1 always false-alarms or misclassifies, 2 ticks never do. True
        // probabilities ramp by 0.05 per tick, so every threshold is error-free at 2 ticks and
        // the tie goes to the fastest, the lowest threshold.
        let mut flights = Vec::new();
        let mut traces = Vec::new();
        for c in DamageCase::ALL {
            for _ in 0..5 {
                flights.push(flight(c));
                traces.push(ramp(c, 0.05, 0.95));
            }
        }
        let (rule, grid) = search_thresholds(
            &flights,
            &traces,
            6,
            &[0.4, 0.5, 0.6, 0.65, 0.75],
            &[1, 2, 3],
        );
        assert_eq!(rule, Rule::new(0.4, 2));
        assert!(grid.iter().filter(|g| g.steps == 1).all(|g| g.error > 0.5));
        assert!(grid.iter().filter(|g| g.steps >= 2).all(|g| g.error == 0.0));
        // With a decoy at 0.7, a threshold above it needs no persistence: equal error, and the
        // shorter persistence wins (the paper's tie-break).
        let traces: Vec<Trace> = flights.iter().map(|f| ramp(f.class, 0.05, 0.7)).collect();
        let (rule, _) = search_thresholds(&flights, &traces, 6, &[0.5, 0.75], &[1, 2]);
        assert_eq!(rule, Rule::new(0.75, 1));
    }

    /// The envelope's rates count the false alarms it said OUT_OF_ENVELOPE before, and only
    /// those: a flag at or after the false alert, or an alert after the onset, is not one.
    #[test]
    fn envelope_rates_count_the_false_alarms_flagged_first() {
        let flagged_at = |k: usize| -> Vec<bool> { (0..61).map(|i| i == k).collect() };
        let traced = |class: DamageCase, alert_k: usize, flag_k: usize| {
            let mut t = ramp(class, 0.0, 0.0);
            t.alert = Some((t.t_s[alert_k], DamageCase::Wing));
            t.flagged = flagged_at(flag_k);
            t.envelope = vec![[0.0, 0.0]; 61];
            t
        };
        let mut early = flight(DamageCase::Tail);
        early.onset_s = 6.0;
        let flights = [
            flight(DamageCase::Nominal),
            flight(DamageCase::Nominal),
            flight(DamageCase::Wing),
            early,
        ];
        let traces = vec![
            // Flagged at 5.10 s, false alert at 5.50 s: flagged first.
            traced(DamageCase::Nominal, 10, 2),
            // Flagged only at the alert's own tick: not first.
            traced(DamageCase::Nominal, 10, 10),
            // An alert after the onset is no false alarm.
            traced(DamageCase::Wing, 10, 2),
            // Alert at 5.50 s before the 6 s onset, flagged at 5.05 s: flagged first.
            traced(DamageCase::Tail, 10, 1),
        ];
        let e = envelope_rates(&flights, &traces);
        assert_eq!(
            (e.false_alarm_flights, e.false_alarms_flagged_first),
            (3, 2),
            "{e:?}"
        );
        assert_eq!(e.nominal_flights_flagged, 2);
    }

    #[test]
    fn metrics_count_false_alarms_and_misses() {
        let rule = Rule::new(0.575, 2);
        let flights = vec![
            flight(DamageCase::Nominal),
            flight(DamageCase::Wing),
            flight(DamageCase::Tail),
        ];
        let traces = vec![
            ramp(DamageCase::Tail, 0.05, 0.0),
            ramp(DamageCase::Wing, 0.05, 0.0),
            ramp(DamageCase::Nominal, 0.0, 0.0),
        ];
        let m = metrics(&rule, &flights, &traces, 6);
        assert_eq!(m.flights, 3);
        assert_eq!(m.false_alarms, 1);
        assert_eq!(m.false_negatives, 1);
        assert!((m.accuracy - 1.0 / 3.0).abs() < 1e-12);
        // The nominal flight's alert is a false alarm, whatever class it named.
        assert_eq!(m.confusion["nominal"]["false_alarm"], 1);
        assert_eq!(m.confusion["nominal"]["tail"], 0);
        assert_eq!(m.confusion["tail"]["nominal"], 1);
        let w = m.detection_time_s["wing"];
        // 0.3 + 0.05 k > 0.575 first at k = 6, held at k = 7: 0.35 s.
        assert_eq!(w.n, 1);
        assert!((w.mean - 0.35).abs() < 1e-9, "{w:?}");
    }

    #[test]
    fn metrics_break_closed_loop_flights_down_by_the_segment_of_their_onset() {
        let rule = Rule::new(0.575, 2);
        let mut flights = vec![
            flight(DamageCase::Nominal),
            flight(DamageCase::Wing),
            flight(DamageCase::Tail),
            flight(DamageCase::Wing),
        ];
        for (f, seg) in flights.iter_mut().zip(["turn", "turn", "climb", "level"]) {
            f.segment = Some(seg);
        }
        let traces = vec![
            ramp(DamageCase::Nominal, 0.0, 0.0),
            ramp(DamageCase::Wing, 0.05, 0.0),
            ramp(DamageCase::Nominal, 0.0, 0.0),
            ramp(DamageCase::Wing, 0.05, 0.0),
        ];
        let m = metrics(&rule, &flights, &traces, 6);
        let turn = m.by_segment["turn"];
        assert_eq!(
            (turn.flights, turn.correct, turn.damaged, turn.detected),
            (2, 2, 1, 1)
        );
        assert!((turn.mean_detection_s - 0.35).abs() < 1e-9, "{turn:?}");
        let climb = m.by_segment["climb"];
        assert_eq!((climb.flights, climb.correct, climb.detected), (1, 0, 0));
        assert!(climb.mean_detection_s.is_nan());
        assert_eq!(m.by_segment["level"].accuracy, 1.0);
        assert!(!m.by_segment.contains_key("descent"));
        // By class within each: the turn's nominal and wing flights both right, the climb's
        // tail missed.
        assert_eq!(m.by_segment_class["turn"]["nominal"], [1, 1]);
        assert_eq!(m.by_segment_class["turn"]["wing"], [1, 1]);
        assert_eq!(m.by_segment_class["climb"]["tail"], [1, 0]);
        assert!(!m.by_segment_class["climb"].contains_key("wing"));
        assert!(
            m.to_string()
                .contains("onset in a climb segment: 1 flights, accuracy 0.0000")
        );
        // Paper flights carry no segment: no breakdown, and none in metrics.json.
        for f in &mut flights {
            f.segment = None;
        }
        let m = metrics(&rule, &flights, &traces, 6);
        assert!(m.by_segment.is_empty() && m.by_segment_class.is_empty());
        let v = serde_json::to_value(&m).unwrap();
        assert!(v.get("by_segment").is_none() && v.get("by_segment_class").is_none());
    }

    /// A damaged flight whose only alert came before its onset, naming its own class, is a
    /// false alarm: in the confusion matrix's false-alarm column, off the diagonal, so the
    /// diagonal is the flights counted correct (issue 16).
    #[test]
    fn an_early_alert_naming_the_true_class_is_a_false_alarm_off_the_diagonal() {
        let rule = Rule::new(0.575, 2);
        // Wing at 0.9 from 4.0 s to 4.5 s, then nominal to the end: before the 5 s onset.
        let mut early = ramp(DamageCase::Nominal, 0.0, 0.0);
        early.t_s = (0..61).map(|k| 4.0 + 0.05 * k as f64).collect();
        for (k, row) in early.proba.chunks_exact_mut(6).enumerate() {
            if k < 10 {
                row.copy_from_slice(&[0.1, 0.9, 0.0, 0.0, 0.0, 0.0]);
            }
        }
        let flights = vec![
            flight(DamageCase::Nominal),
            flight(DamageCase::Wing),
            flight(DamageCase::Wing),
        ];
        let traces = vec![
            ramp(DamageCase::Nominal, 0.0, 0.0),
            ramp(DamageCase::Wing, 0.05, 0.0),
            early,
        ];
        let o = outcome(&rule, &flights[2], &traces[2], 6);
        assert_eq!((o.predicted, o.false_alarm), (DamageCase::Wing, true));
        let m = metrics(&rule, &flights, &traces, 6);
        assert_eq!(m.false_alarms, 1);
        assert_eq!(m.confusion["wing"]["false_alarm"], 1);
        assert_eq!(m.confusion["wing"]["wing"], 1);
        let diagonal: usize = m.classes.iter().map(|c| m.confusion[c][c]).sum();
        assert_eq!(diagonal as f64 / m.flights as f64, m.accuracy);
        assert!((m.accuracy - 2.0 / 3.0).abs() < 1e-12);
        for (c, n) in [("nominal", 1), ("wing", 2), ("tail", 0)] {
            assert_eq!(m.confusion[c].values().sum::<usize>(), n, "{c}");
        }
        // The model file's summary: the same counts, false alarms in a last column.
        let s = m.summary();
        assert_eq!(s.confusion[DamageCase::Wing.index()], [0, 1, 0, 0, 0, 0, 1]);
        assert_eq!(s.confusion[0], [1, 0, 0, 0, 0, 0, 0]);
    }

    /// The trace is the scorer's: one window per tick from the first full window, and the
    /// rule applied to it gives the scorer's own alert, on a damaged and a nominal flight.
    #[test]
    fn traces_come_from_the_scorer_and_agree_with_its_alert() {
        use crate::sim::{self, FlightSpec};
        use crate::train::dataset::LabeledFlight;
        let model = crate::model::shipped_model().unwrap();
        for case in [DamageCase::Tail, DamageCase::Nominal] {
            let spec = FlightSpec::paper(DesignPoint::from_seed(11), case);
            let lf = LabeledFlight {
                class: case,
                onset_s: spec.onset_s,
                design: spec.design,
                flight: sim::simulate(&spec).unwrap().flight,
                segment: None,
            };
            let tr = &traces(&model, std::slice::from_ref(&lf), false)[0];
            let n = ((lf.flight.duration_s() - model.window_s) / model.tick_period_s).round();
            assert_eq!(tr.t_s.len(), n as usize + 1, "{case}");
            assert_eq!(tr.t_s[0], model.window_s);
            let o = outcome(&model.rule, &lf, tr, model.n_classes());
            assert_eq!(o.alert_s, tr.alert.map(|a| a.0), "{case}");
            if let Some((_, c)) = tr.alert {
                assert_eq!(o.predicted, c, "{case}");
            }
            assert_eq!(o.predicted, case, "{case}");
        }
    }
}

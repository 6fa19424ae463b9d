//! Report figures and files: the model card, metrics.json, report.md and the PNG figures that
//! stand beside the paper's Table 2 and Figures 2-10.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::dataset::LabeledFlight;
use super::evaluate::{FALSE_ALARM, Metrics, Trace, outcome_with};
use super::pipeline::TrainOutput;
use crate::model::Model;
use crate::plot::{self, PlotError, Series, class_color};
use crate::telemetry::DamageCase;

/// The readable model card written beside a model file.
#[derive(Debug, Clone, Serialize)]
pub struct Card<'a> {
    /// Model file format version.
    pub format_version: u16,
    /// Channels with units, in feature order.
    pub channels: Vec<String>,
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Window, s.
    pub window_s: f64,
    /// Samples per window.
    pub window_samples: usize,
    /// Scoring period, s.
    pub tick_period_s: f64,
    /// Feature transform.
    pub features: &'static str,
    /// Per-channel feature scales.
    pub feature_scales: Vec<f32>,
    /// The response fit takes the airflow angles
    /// ([`crate::features::FeatureSpec::response_airflow`]).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub response_airflow: bool,
    /// The short-change block's lags ([`crate::features::FeatureSpec::short_rows`]), when it
    /// has one.
    #[serde(skip_serializing_if = "is_no_samples")]
    pub short_lags: usize,
    /// The samples between its lags.
    #[serde(skip_serializing_if = "is_no_samples")]
    pub short_step_samples: usize,
    /// Principal components kept.
    pub n_components: usize,
    /// Precision of the stored basis values: `"f16"` when every one is exactly a
    /// half-precision number (the tick then streams the half-size copy), else `"f32"`.
    pub basis_precision: &'static str,
    /// Trees.
    pub n_trees: usize,
    /// Forest nodes.
    pub n_nodes: usize,
    /// The forest's minimum node size to split, when larger than 1 (grown until pure).
    #[serde(skip_serializing_if = "is_one")]
    pub min_node_size: usize,
    /// The learned rule (shared by every class).
    pub rule: crate::model::rule::Rule,
    /// The classes held to a threshold and persistence of their own, by name.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub rule_classes: std::collections::BTreeMap<String, crate::model::rule::ClassRule>,
    /// The sum every class without a rule of its own is held to instead of the streak above.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rule_sum: Option<crate::model::rule::SumRule>,
    /// The classes held to a sum of their own, by name.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub rule_sum_classes: std::collections::BTreeMap<String, crate::model::rule::SumRule>,
    /// The lowest probability threshold the rule search tried, when not the paper's 0.400.
    #[serde(skip_serializing_if = "is_paper_grid")]
    pub rule_grid_from: f32,
    /// How the rule was searched within a false-alarm budget on nominal flights, when it was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rule_search: Option<CardRuleSearch>,
    /// Classes.
    pub classes: &'a [String],
    /// Training provenance.
    pub provenance: &'a crate::model::file::Provenance,
    /// Evaluation on the test seed.
    pub evaluation: &'a Metrics,
    /// The out-of-envelope test's limits and persistence (models with one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub envelope: Option<CardEnvelope>,
    /// The implied-weight test of the envelope (models with one): `S C_L`'s coefficients,
    /// the running average's time constant and its range.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weight_check: Option<&'a crate::model::envelope::WeightCheck>,
    /// A gated model: the gate and the rough-air member (the fields above are the calm-air
    /// member's, but `evaluation`, which is the gated model's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gate: Option<CardGate>,
}

/// A gated model's gate and rough-air member, as the card shows them.
#[derive(Debug, Clone, Serialize)]
pub struct CardGate {
    /// The command channel whose activity chooses the member.
    pub channel: String,
    /// The rough-air member takes over above this activity (channel unit per sample).
    pub rise: f32,
    /// And hands back below this one.
    pub fall: f32,
    /// The command that reproduces `evaluation`.
    pub evaluated_with: String,
    /// Principal components of the rough-air member.
    pub rough_n_components: usize,
    /// Its trees.
    pub rough_n_trees: usize,
    /// Its forest nodes.
    pub rough_n_nodes: usize,
    /// Its rule.
    pub rough_rule: crate::model::rule::Rule,
    /// Its classes held to a rule of their own.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub rough_rule_classes: std::collections::BTreeMap<String, crate::model::rule::ClassRule>,
    /// Its shared sum, when it has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rough_rule_sum: Option<crate::model::rule::SumRule>,
    /// Its classes held to a sum of their own.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub rough_rule_sum_classes: std::collections::BTreeMap<String, crate::model::rule::SumRule>,
    /// Its envelope.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rough_envelope: Option<CardEnvelope>,
    /// Its training provenance.
    pub rough_provenance: crate::model::file::Provenance,
}

fn is_paper_grid(p: &f32) -> bool {
    *p == crate::train::evaluate::PAPER_GRID_FROM
}

fn is_zero<T: Default + PartialEq>(x: &T) -> bool {
    *x == T::default()
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

fn is_no_samples(n: &usize) -> bool {
    *n == 0
}

/// The rule search within a false-alarm budget, as the card shows it.
#[derive(Debug, Clone, Serialize)]
pub struct CardRuleSearch {
    /// Hours of nominal flight searched on.
    pub nominal_hours: f64,
    /// The share of those hours flown in still air, when one was asked for.
    #[serde(skip_serializing_if = "is_zero")]
    pub still_share: f64,
    /// The share flown at the top of the W20 range, when one was asked for.
    #[serde(skip_serializing_if = "is_zero")]
    pub top_share: f64,
    /// False alarms the rule gives there.
    pub nominal_false_alarms: usize,
    /// Its validation error.
    pub validation_error: f64,
    /// The best rule shared by every class within the same budget, for comparison (with a
    /// class held to its own): the rule, its validation error and its false alarms.
    pub shared: Option<(String, f64, usize)>,
    /// The margin the rule keeps to the budget, when it keeps one.
    #[serde(skip_serializing_if = "is_zero")]
    pub margin: f32,
    /// The margins a held-out search tried and the false alarms each one's rules gave on the
    /// halves they were not searched on.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub margin_checks: Vec<crate::train::evaluate::MarginCheck>,
}

impl CardRuleSearch {
    /// The card's view of a search over `hours` of nominal flight.
    pub fn of(
        found: &crate::train::evaluate::BudgetedRule,
        hours: f64,
        still_share: f64,
        top_share: f64,
    ) -> CardRuleSearch {
        CardRuleSearch {
            nominal_hours: hours,
            still_share,
            top_share,
            nominal_false_alarms: found.nominal_false_alarms,
            validation_error: found.validation_error,
            shared: found.shared.map(|(r, e, a)| (r.spec(), e, a)),
            margin: found.margin,
            margin_checks: found.margin_checks.clone(),
        }
    }
}

/// The envelope as the card shows it.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CardEnvelope {
    /// SPE (Q) limit.
    pub spe_limit: f32,
    /// Hotelling's T^2 limit.
    pub t2_limit: f32,
    /// Windows in a row beyond a limit before OUT_OF_ENVELOPE.
    pub ticks: u32,
}

/// The model card of `model` with its test metrics.
pub fn card<'a>(model: &'a Model, metrics: &'a Metrics) -> Card<'a> {
    Card {
        format_version: model.format_version(),
        channels: model
            .channels
            .iter()
            .map(|c| format!("{} [{}]", c.name, c.unit))
            .collect(),
        sample_rate_hz: model.sample_rate_hz,
        window_s: model.window_s,
        window_samples: model.features.window_samples,
        tick_period_s: model.tick_period_s,
        features: model.features.kind.name(),
        feature_scales: model.features.scales[..model.features.n_channels()].to_vec(),
        response_airflow: model.features.response_airflow,
        short_lags: model.features.short_rows,
        short_step_samples: if model.features.short_rows > 0 {
            model.features.short_step
        } else {
            0
        },
        n_components: model.projection.n_components(),
        basis_precision: model.projection.precision_name(),
        n_trees: model.forest.n_trees(),
        n_nodes: model.forest.n_nodes(),
        min_node_size: 1,
        rule: model.rule,
        rule_classes: model.rule.named_classes(),
        rule_sum: model.rule.sum,
        rule_sum_classes: model.rule.named_sum_classes(),
        rule_grid_from: crate::train::evaluate::PAPER_GRID_FROM,
        rule_search: None,
        classes: &model.classes,
        provenance: &model.provenance,
        evaluation: metrics,
        envelope: model.envelope.as_ref().map(card_envelope),
        weight_check: model.weight_check.as_ref(),
        gate: model.gated.as_ref().map(|g| CardGate {
            channel: g
                .gate
                .channel()
                .map_or_else(|| g.gate.channel.to_string(), |c| c.name().to_string()),
            rise: g.gate.rise,
            fall: g.gate.fall,
            evaluated_with: String::new(),
            rough_n_components: g.rough.projection.n_components(),
            rough_n_trees: g.rough.forest.n_trees(),
            rough_n_nodes: g.rough.forest.n_nodes(),
            rough_rule: g.rough.rule,
            rough_rule_classes: g.rough.rule.named_classes(),
            rough_rule_sum: g.rough.rule.sum,
            rough_rule_sum_classes: g.rough.rule.named_sum_classes(),
            rough_envelope: g.rough.envelope.as_ref().map(card_envelope),
            rough_provenance: g.rough.provenance.clone(),
        }),
    }
}

fn card_envelope(e: &crate::model::envelope::Envelope) -> CardEnvelope {
    CardEnvelope {
        spe_limit: e.spe_limit,
        t2_limit: e.t2_limit,
        ticks: e.ticks,
    }
}

/// Figures 2 (CPVE) and 3 (OOB error) of a training run into `dir`.
///
/// # Errors
/// [`PlotError`] if a file cannot be written.
pub fn training_figures(dir: &Path, out: &TrainOutput) -> Result<(), PlotError> {
    let n = out.pca.cpve.len().min(200);
    plot::lines(
        &dir.join("fig2-cpve.png"),
        &format!(
            "Variance explained vs number of PCs (kept {})",
            out.pca.n_components
        ),
        "principal components",
        "cumulative proportion of variance",
        &[Series {
            label: "CPVE",
            color: plot::class_color(DamageCase::Elevator),
            points: (0..n).map(|k| ((k + 1) as f64, out.pca.cpve[k])).collect(),
        }],
    )?;
    plot::lines(
        &dir.join("fig3-oob.png"),
        "Out-of-bag error",
        "trees",
        "OOB error (per window)",
        &[Series {
            label: "OOB",
            color: plot::class_color(DamageCase::Wing),
            points: out
                .oob_error_by_trees
                .iter()
                .enumerate()
                .map(|(k, e)| ((k + 1) as f64, *e))
                .collect(),
        }],
    )
}

/// Figures 4-10 of the evaluation `metrics` of `flights` into `dir`: probability traces of the
/// first flight of each class, detection-time histograms per class (up to the metrics'
/// horizon), the share of each class told by each time after the onset (Figure 8,
/// [`crate::train::evaluate::DetectionCurve`]), and the tick compute-time histogram.
///
/// # Errors
/// [`PlotError`] if a file cannot be written.
pub fn evaluation_figures(
    dir: &Path,
    model: &Model,
    flights: &[LabeledFlight],
    traces: &[Trace],
    metrics: &Metrics,
) -> Result<(), PlotError> {
    let horizon_s = metrics.horizon_s;
    let nc = model.n_classes();
    for class in DamageCase::ALL {
        let Some(k) = flights.iter().position(|f| f.class == class) else {
            continue;
        };
        let (lf, tr) = (&flights[k], &traces[k]);
        let series: Vec<Series<'_>> = DamageCase::ALL
            .iter()
            .map(|c| Series {
                label: c.name(),
                color: class_color(*c),
                points: tr
                    .t_s
                    .iter()
                    .enumerate()
                    .map(|(i, t)| (*t, tr.proba[i * nc + c.index()] as f64))
                    .collect(),
            })
            .collect();
        plot::lines(
            &dir.join(format!("fig4-trace-{}.png", class.name())),
            &format!(
                "Probability trace, true class {} (onset {:.2} s)",
                class.name(),
                lf.onset_s
            ),
            "time (s)",
            "class probability",
            &series,
        )?;
    }
    let rules = model.rules();
    for class in DamageCase::DAMAGED {
        let times: Vec<f64> = flights
            .iter()
            .zip(traces)
            .filter(|(f, _)| f.class == class)
            .filter_map(|(f, t)| {
                let o = outcome_with(&rules, f, t, nc, horizon_s);
                (o.predicted == class && !o.false_alarm)
                    .then(|| o.alert_s.map(|a| a - f.onset_s))
                    .flatten()
            })
            .collect();
        plot::histogram(
            &dir.join(format!("fig7-detection-{}.png", class.name())),
            &format!(
                "Time to detect {} damage (n = {})",
                class.name(),
                times.len()
            ),
            "seconds after onset",
            &times,
            20,
            class_color(class),
        )?;
    }
    let curve = &metrics.detection_curve;
    let series: Vec<Series<'_>> = DamageCase::DAMAGED
        .iter()
        .map(|c| Series {
            label: c.name(),
            color: class_color(*c),
            points: std::iter::once((0.0, 0.0))
                .chain(
                    curve.correct[c.name()]
                        .iter()
                        .enumerate()
                        .map(|(k, &v)| ((k + 1) as f64 * curve.step_s, v)),
                )
                .collect(),
        })
        .collect();
    plot::lines(
        &dir.join("fig8-detection-curve.png"),
        "Share of each damage class told by each time after the onset",
        "seconds after onset",
        "share detected with the right class",
        &series,
    )?;
    let compute: Vec<f64> = traces
        .iter()
        .flat_map(|t| t.compute_us.iter().copied())
        .collect();
    plot::histogram(
        &dir.join("fig10-tick-compute.png"),
        &format!("Tick compute time ({} ticks)", compute.len()),
        "microseconds",
        &compute,
        40,
        class_color(DamageCase::Stabilizer),
    )
}

/// report.md of an evaluation.
pub fn report_md(model: &Model, m: &Metrics, title: &str, command: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# {title}\n");
    let _ = writeln!(s, "Command: `{command}`\n");
    let _ = writeln!(
        s,
        "Model: {} features{}, {} components, {} trees, rule {} of {} s; trained with seed {} ({} flights per class).\n",
        model.features.kind.name(),
        if model.features.channels.commands() {
            " of the kinematic channels and the autopilot's commands"
        } else {
            ""
        },
        model.projection.n_components(),
        model.forest.n_trees(),
        m.thresholds.rule(),
        model.tick_period_s,
        model.provenance.train_seed,
        model.provenance.train_flights_per_class
    );
    let _ = writeln!(
        s,
        "| flights | accuracy | false negatives | false alarms |\n|---|---|---|---|\n| {} | {:.4} | {} | {} |\n",
        m.flights, m.accuracy, m.false_negatives, m.false_alarms
    );
    let _ = writeln!(
        s,
        "## Confusion matrix (Table 2): true class in rows, prediction in columns (\"nominal\" = no alert, \"{FALSE_ALARM}\" = the first alert came before the onset or on a nominal flight; the diagonal is the correct flights)\n"
    );
    let columns: Vec<&str> = m
        .classes
        .iter()
        .map(String::as_str)
        .chain([FALSE_ALARM])
        .collect();
    let _ = write!(s, "| true \\ predicted |");
    for c in &columns {
        let _ = write!(s, " {c} |");
    }
    let _ = writeln!(s);
    let _ = writeln!(s, "|---|{}", "---|".repeat(columns.len()));
    for t in &m.classes {
        let _ = write!(s, "| {t} |");
        for p in &columns {
            let _ = write!(
                s,
                " {} |",
                m.confusion
                    .get(t)
                    .and_then(|r| r.get(*p))
                    .copied()
                    .unwrap_or(0)
            );
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "\n## Detection time after onset, correct detections (Figures 7-9)\n"
    );
    let _ = writeln!(
        s,
        "| class | n | mean (s) | median (s) | p95 (s) | max (s) |\n|---|---|---|---|---|---|"
    );
    for (c, t) in &m.detection_time_s {
        let _ = writeln!(
            s,
            "| {c} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
            t.n, t.mean, t.median, t.p95, t.max
        );
    }
    let curve = &m.detection_curve;
    let marks = curve.marks();
    if !marks.is_empty() {
        let _ = writeln!(
            s,
            "\n## Told by each time after onset (Figure 8): the share of each class's flights whose first alert named it (in brackets: named another class)\n"
        );
        let _ = write!(s, "| class |");
        for t in &marks {
            let _ = write!(s, " {t} s |");
        }
        let _ = writeln!(s, "\n|---|{}", "---|".repeat(marks.len()));
        for c in DamageCase::DAMAGED {
            let _ = write!(s, "| {} |", c.name());
            for &t in &marks {
                let right = curve.correct_by(c.name(), t).unwrap_or(f64::NAN);
                let wrong = curve.misclassified_by(c.name(), t).unwrap_or(f64::NAN);
                let _ = write!(s, " {right:.2} ({wrong:.2}) |");
            }
            let _ = writeln!(s);
        }
    }
    if !m.by_segment.is_empty() {
        let _ = writeln!(
            s,
            "\n## By what the mission was flying at the onset\n\n| segment | flights | accuracy | damaged detected | mean detection (s) |\n|---|---|---|---|---|"
        );
        for (k, r) in &m.by_segment {
            let _ = writeln!(
                s,
                "| {k} | {} | {:.4} | {} of {} | {:.3} |",
                r.flights, r.accuracy, r.detected, r.damaged, r.mean_detection_s
            );
        }
        let _ = write!(
            s,
            "\nFlights classified correctly of those of each class, by segment:\n\n| segment |"
        );
        for c in DamageCase::ALL {
            let _ = write!(s, " {} |", c.name());
        }
        let _ = writeln!(s, "\n|---|{}", "---|".repeat(DamageCase::ALL.len()));
        for (k, row) in &m.by_segment_class {
            let _ = write!(s, "| {k} |");
            for c in DamageCase::ALL {
                let [n, right] = row.get(c.name()).copied().unwrap_or([0, 0]);
                let _ = write!(s, " {right} of {n} |");
            }
            let _ = writeln!(s);
        }
    }
    let _ = writeln!(
        s,
        "\n## Tick compute time (Figure 10)\n\nmedian {:.1} us, p99 {:.1} us, max {:.1} us per tick (window copy, features, projection, forest), one core.\n",
        m.tick_compute_us.median, m.tick_compute_us.p99, m.tick_compute_us.max
    );
    let _ = writeln!(s, "## Figures\n");
    for c in DamageCase::ALL {
        let _ = writeln!(s, "- ![trace {0}](fig4-trace-{0}.png)", c.name());
    }
    for c in DamageCase::DAMAGED {
        let _ = writeln!(s, "- ![detection {0}](fig7-detection-{0}.png)", c.name());
    }
    let _ = writeln!(s, "- ![told by each time](fig8-detection-curve.png)");
    let _ = writeln!(s, "- ![tick compute](fig10-tick-compute.png)");
    s
}

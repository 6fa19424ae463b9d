//! Training and evaluation: `train`, `evaluate`, `export-windows`.

use std::fs;

use anyhow::{Context, Result, bail};

use super::args::{EvaluateArgs, ExportArgs, GateArgs, TestSetArgs, TrainArgs};
use super::{UsageError, write_atomically, write_json};

pub fn run_train(a: &TrainArgs) -> Result<u8> {
    use damage_monitor::train::{dataset, evaluate, pipeline, report};
    // The model and its card are written at the end: a path they cannot take fails now, not
    // after minutes of training.
    super::check_output_path("--out", &a.out)?;
    // So is the report folder: made now (as `evaluate` makes its own first).
    if let Some(dir) = &a.report {
        fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut cfg = pipeline::TrainConfig::paper(a.seed);
    cfg.flights_per_class = a.flights_per_class;
    cfg.validation_flights_per_class =
        a.validation_flights_per_class
            .unwrap_or(pipeline::default_validation_flights_per_class(
                a.flights_per_class,
            ));
    cfg.test_flights_per_class = a.test_flights_per_class.unwrap_or(a.flights_per_class);
    if cfg.test_flights_per_class == 0 {
        bail!(UsageError(
            "--test-flights-per-class must be at least 1".into()
        ));
    }
    if cfg.validation_flights_per_class == 0 {
        bail!(UsageError(
            "--validation-flights-per-class must be at least 1".into()
        ));
    }
    cfg.rate_hz = a.rate_hz;
    if !(a.tick_hz.is_finite() && a.tick_hz > 0.0 && a.tick_hz <= a.rate_hz) {
        bail!(UsageError(format!(
            "--tick-hz {} must be positive and at most the telemetry rate {} Hz",
            a.tick_hz, a.rate_hz
        )));
    }
    cfg.tick_period_s = 1.0 / a.tick_hz;
    cfg.features = a.features;
    cfg.labeling = if a.paper_labels {
        dataset::Labeling::Paper
    } else {
        dataset::Labeling::Honest
    };
    cfg.n_trees = a.trees;
    if a.min_node_size == 0 {
        bail!(UsageError("--min-node-size must be at least 1".into()));
    }
    cfg.min_node_size = a.min_node_size;
    if a.paper_windows {
        cfg.early_windows_s.clear();
    }
    if let Some(e) = &a.early_windows_s {
        if e.iter().any(|v| !(v.is_finite() && *v > 0.0 && *v <= 10.0)) {
            bail!(UsageError(format!(
                "--early-windows-s {e:?}: each must be in (0, 10] s"
            )));
        }
        cfg.early_windows_s = e.clone();
    }
    let ok = |v: f64, lo: f64| v.is_finite() && v >= lo && v <= 60.0;
    if !(ok(a.post_onset_s, 0.0) && ok(a.window_step_s, 0.01)) {
        bail!(UsageError(format!(
            "--post-onset-s {} must be 0 to 60 s and --window-step-s {} 0.01 to 60 s",
            a.post_onset_s, a.window_step_s
        )));
    }
    cfg.post_onset_s = a.post_onset_s;
    cfg.window_step_s = a.window_step_s;
    cfg.recent_s = a.recent_s;
    cfg.turbulence = a.realism.turbulence;
    (cfg.sensor_noise, cfg.noise_scale) = a.realism.noise();
    cfg.closed_loop = a.scenario == super::args::Scenario::ClosedLoop;
    (cfg.mix, cfg.companion) = a.set.parse()?;
    cfg.duration_s = a.train_duration_s;
    if let Some(r) = &a.train_onset_range_s {
        let (x, y) = parse_range(r)?;
        cfg.onset = dataset::Onset::Range(x, y);
    }
    cfg.recent_weight = a.recent_weight;
    cfg.long_period_s = a.long_period_s;
    cfg.channels = a.channels;
    cfg.recent_reference = a.recent_reference;
    if !(a.short_step_s.is_finite() && a.short_step_s > 0.0) {
        bail!(UsageError(format!(
            "--short-step-s {} must be a positive number of seconds",
            a.short_step_s
        )));
    }
    cfg.short_lags = a.short_lags;
    cfg.short_step_s = a.short_step_s;
    cfg.short_weight = a.short_weight;
    cfg.response_weight = a.response_weight;
    cfg.response_s = a.response_s.unwrap_or(0.0);
    cfg.response_airflow = a.response_airflow;
    if a.response_airflow && (a.response_weight <= 0.0 || a.recent_s <= 0.0) {
        bail!(UsageError(
            "--response-airflow needs a response block (--response-weight above 0, with --recent-s above 0)".into()
        ));
    }
    if a.response_airflow && a.response_s.unwrap_or(a.recent_s) * a.rate_hz < 4.0 - 1e-9 {
        bail!(UsageError(format!(
            "--response-airflow needs a response fit of 5 samples or more at {} Hz",
            a.rate_hz
        )));
    }
    cfg.pre_onset_step_s = a.pre_onset_step_s;
    cfg.half_precision_basis = a.basis_precision == "f16";
    if !(a.cpve > 0.0 && a.cpve <= 1.0) {
        bail!(UsageError(format!("--cpve {} must be in (0, 1]", a.cpve)));
    }
    cfg.cpve_threshold = a.cpve;
    cfg.pca = match a.pca.as_str() {
        "exact" => pipeline::PcaRoute::Exact,
        "randomized" => pipeline::PcaRoute::Randomized,
        _ => pipeline::PcaRoute::Auto,
    };
    if let Some(r) = &a.rule {
        cfg.fixed_rule = Some(super::parse_rule("--rule", r)?);
    }
    let hours = a.rule_nominal_hours;
    if !(hours.is_finite() && (0.0..=pipeline::MAX_RULE_NOMINAL_HOURS).contains(&hours)) {
        bail!(UsageError(format!(
            "--rule-nominal-hours {hours} must be in [0, {}]",
            pipeline::MAX_RULE_NOMINAL_HOURS
        )));
    }
    if hours > 0.0 && a.rule.is_some() {
        bail!(UsageError(
            "--rule gives the rule; --rule-nominal-hours searches it: give one".into()
        ));
    }
    let margin = match a.rule_margin.trim() {
        "held-out" => evaluate::RuleMargin::HeldOut,
        m => match m.parse::<f32>() {
            Ok(m) if m.is_finite() && (0.0..=0.5).contains(&m) => evaluate::RuleMargin::Fixed(m),
            _ => bail!(UsageError(format!(
                "--rule-margin {:?} must be a number in [0, 0.5] or held-out",
                a.rule_margin
            ))),
        },
    };
    if hours == 0.0
        && (a.rule_per_class
            || a.rule_sums
            || a.rule_false_alarms > 0
            || a.rule_nominal_still_share > 0.0
            || a.rule_nominal_top_share > 0.0)
    {
        bail!(UsageError(
            "--rule-per-class, --rule-sums, --rule-false-alarms, --rule-nominal-still-share and --rule-nominal-top-share need --rule-nominal-hours".into()
        ));
    }
    if hours == 0.0 && margin != evaluate::RuleMargin::Fixed(0.0) {
        bail!(UsageError(
            "--rule-margin needs --rule-nominal-hours".into()
        ));
    }
    for (flag, v) in [
        ("--rule-nominal-still-share", a.rule_nominal_still_share),
        ("--rule-nominal-top-share", a.rule_nominal_top_share),
    ] {
        if !(v.is_finite() && (0.0..1.0).contains(&v)) {
            bail!(UsageError(format!(
                "{flag} {v} must be at least 0 and below 1"
            )));
        }
    }
    if a.rule_nominal_still_share + a.rule_nominal_top_share >= 1.0 {
        bail!(UsageError(format!(
            "--rule-nominal-still-share {} and --rule-nominal-top-share {} must leave some of the nominal flights to the W20 range (their sum below 1)",
            a.rule_nominal_still_share, a.rule_nominal_top_share
        )));
    }
    if !(a.rule_sum_drift_from.is_finite()
        && (evaluate::SUM_DRIFT_FROM..=evaluate::SUM_DRIFT_TO).contains(&a.rule_sum_drift_from))
    {
        bail!(UsageError(format!(
            "--rule-sum-drift-from {} must be in [{}, {}]",
            a.rule_sum_drift_from,
            evaluate::SUM_DRIFT_FROM,
            evaluate::SUM_DRIFT_TO
        )));
    }
    if a.rule_sum_drift_from != evaluate::SUM_DRIFT_FROM && !a.rule_sums {
        bail!(UsageError("--rule-sum-drift-from needs --rule-sums".into()));
    }
    if !(a.rule_grid_from.is_finite() && (0.05..=0.9).contains(&a.rule_grid_from)) {
        bail!(UsageError(format!(
            "--rule-grid-from {} must be in [0.05, 0.9]",
            a.rule_grid_from
        )));
    }
    cfg.rule_grid_from = a.rule_grid_from;
    if hours > 0.0 {
        cfg.rule_budget = Some(pipeline::RuleBudget {
            nominal_hours: hours,
            false_alarms: a.rule_false_alarms,
            per_class: a.rule_per_class,
            sums: a.rule_sums.then_some(a.rule_sum_drift_from),
            still_share: a.rule_nominal_still_share,
            top_share: a.rule_nominal_top_share,
            margin,
        });
    }
    let ticks = a
        .envelope_ticks
        .unwrap_or(if cfg.closed_loop { 10 } else { 0 });
    if ticks > 0 {
        let quantile_ok = a.envelope_quantile > 0.0 && a.envelope_quantile <= 1.0;
        let margin_ok = a.envelope_margin.is_finite() && a.envelope_margin > 0.0;
        if !(quantile_ok && margin_ok && ticks <= 1000) {
            bail!(UsageError(format!(
                "envelope: quantile {} must be in (0, 1], margin {} positive, ticks {ticks} at most 1000",
                a.envelope_quantile, a.envelope_margin
            )));
        }
        cfg.envelope = Some(pipeline::EnvelopeFit {
            quantile: a.envelope_quantile,
            margin: a.envelope_margin,
            ticks,
        });
    }
    cfg.progress = true;
    if a.flights_per_class == 0 || a.trees == 0 {
        bail!(UsageError(
            "--flights-per-class and --trees must be at least 1".into()
        ));
    }
    let out = match pipeline::train(&cfg) {
        Ok(o) => o,
        Err(pipeline::TrainError::Config(m)) => bail!(UsageError(m)),
        Err(e) => return Err(e.into()),
    };
    let mut model = out.model.clone();
    let test = dataset::simulate_set(&cfg.set(2, cfg.test_flights_per_class))?;
    let traces = evaluate::traces(&model, &test, true);
    let metrics = evaluate::metrics(&model.rule, &test, &traces, model.n_classes());
    model.evaluation = Some(metrics.summary());
    write_atomically(&a.out, |w| w.write_all(&model.to_bytes()))?;
    let card_path = a.out.with_extension("json");
    let mut card = report::card(&model, &metrics);
    card.rule_search = out.rule_search.as_ref().map(|(found, hours)| {
        let (still, top) = cfg
            .rule_budget
            .map_or((0.0, 0.0), |b| (b.still_share, b.top_share));
        report::CardRuleSearch::of(found, *hours, still, top)
    });
    card.min_node_size = cfg.min_node_size;
    card.rule_grid_from = cfg.rule_grid_from;
    write_json(&card_path, &card)?;
    outln!(
        "wrote {} and {} ({} components, {} trees, {} nodes, OOB error {:.4})",
        a.out.display(),
        card_path.display(),
        model.projection.n_components(),
        model.forest.n_trees(),
        model.forest.n_nodes(),
        model.provenance.oob_error
    );
    outln!(
        "test set (seed {}, {} flights):",
        model.provenance.test_seed,
        test.len()
    );
    outln!("{metrics}");
    if let Some(dir) = &a.report {
        fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        report::training_figures(dir, &out)?;
        report::evaluation_figures(dir, &model, &test, &traces, &metrics)?;
        write_json(&dir.join("metrics.json"), &metrics)?;
        write_json(&dir.join("validation-grid.json"), &out.grid)?;
        let cmd = format!(
            "damage-monitor train --seed {} --flights-per-class {} --rate-hz {}",
            a.seed, a.flights_per_class, a.rate_hz
        );
        let md = report::report_md(&model, &metrics, "Training report: test set", &cmd);
        write_atomically(&dir.join("report.md"), |w| w.write_all(md.as_bytes()))?;
        outln!("wrote the report to {}", dir.display());
    }
    Ok(0)
}

fn parse_range(s: &str) -> Result<(f64, f64)> {
    parse_range_of("--onset-range-s", s, "5:20")
}

fn parse_range_of(flag: &str, s: &str, example: &str) -> Result<(f64, f64)> {
    let bad = || {
        UsageError(format!(
            "{flag} `{s}` must be A:B with 0 <= A <= B, e.g. {example}"
        ))
    };
    let (a, b) = s.split_once(':').ok_or_else(bad)?;
    let (a, b): (f64, f64) = (
        a.trim().parse().map_err(|_| bad())?,
        b.trim().parse().map_err(|_| bad())?,
    );
    if !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b) {
        bail!(bad());
    }
    Ok((a, b))
}

/// The test flights `t` asks for, for `model` (its rate, and its commands on a companion
/// stream), and the horizon its alerts are searched over.
fn test_set(
    model: &damage_monitor::model::Model,
    t: &TestSetArgs,
) -> Result<Vec<damage_monitor::train::dataset::LabeledFlight>> {
    test_set_seeded(model, t, t.seed, t.duration_s, false)
}

/// [`test_set`] with the design's seed `seed` and the flights' length `duration_s` in place
/// of the set's own; with `nominal`, every flight of the design undamaged.
fn test_set_seeded(
    model: &damage_monitor::model::Model,
    t: &TestSetArgs,
    seed: u64,
    duration_s: f64,
    nominal: bool,
) -> Result<Vec<damage_monitor::train::dataset::LabeledFlight>> {
    let spec = test_spec(model, t, seed, duration_s, nominal)?;
    Ok(damage_monitor::train::dataset::simulate_set(&spec)?)
}

/// The set [`test_set_seeded`] flies.
fn test_spec(
    model: &damage_monitor::model::Model,
    t: &TestSetArgs,
    seed: u64,
    duration_s: f64,
    nominal: bool,
) -> Result<damage_monitor::train::dataset::SetSpec> {
    use damage_monitor::train::dataset;
    let onset = match (&t.onset_range_s, t.onset_s) {
        (Some(r), _) => {
            let (x, y) = parse_range(r)?;
            dataset::Onset::Range(x, y)
        }
        (None, Some(t)) => dataset::Onset::Fixed(t),
        (None, None) => dataset::Onset::Fixed(5.0),
    };
    let latest = match onset {
        dataset::Onset::Fixed(t) => t,
        dataset::Onset::Range(_, b) => b,
        dataset::Onset::Never => 0.0,
    };
    if !(duration_s.is_finite() && duration_s > model.window_s) {
        bail!(UsageError(format!(
            "--duration-s {} must exceed the model's {} s window",
            duration_s, model.window_s
        )));
    }
    if !latest.is_finite() || latest < 0.0 || latest > duration_s {
        bail!(UsageError(format!(
            "onset {latest} s must lie within the {duration_s} s flight"
        )));
    }
    if t.flights_per_class == 0 {
        bail!(UsageError("--flights-per-class must be at least 1".into()));
    }
    if !(t.horizon_s.is_finite() && t.horizon_s > 0.0 && t.horizon_s <= duration_s) {
        bail!(UsageError(format!(
            "--horizon-s {} must be positive and at most the {duration_s} s flight",
            t.horizon_s
        )));
    }
    let (mix, mut companion) = t.set.parse()?;
    if let Some(l) = &mut companion {
        l.servo_outputs = model.features.channels.commands();
    }
    let spec = dataset::SetSpec {
        seed,
        flights_per_class: t.flights_per_class,
        onset: if nominal {
            dataset::Onset::Never
        } else {
            onset
        },
        duration_s,
        rate_hz: model.sample_rate_hz,
        turbulence: t.realism.turbulence,
        sensor_noise: t.realism.noise().0,
        noise_scale: t.realism.noise().1,
        closed_loop: t.scenario == super::args::Scenario::ClosedLoop,
        mix,
        companion,
        weight_lb: t.weight_lb,
    };
    Ok(spec)
}

pub fn run_evaluate(a: &EvaluateArgs) -> Result<u8> {
    use damage_monitor::train::{evaluate, report};
    // The report folder first: one that cannot be made fails now, not after the scoring.
    fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut model = damage_monitor::model::load(Some(&a.model))?.0;
    let rules = a
        .rule
        .iter()
        .map(|r| super::parse_rule("--rule", r))
        .collect::<Result<Vec<_>>>()?;
    if !rules.is_empty() && model.gated.is_some() {
        bail!(UsageError(format!(
            "--rule: {} is gated, and each of its members keeps its own rule",
            a.model.display()
        )));
    }
    if let Some(r) = rules.first() {
        model.rule = *r;
    }
    let horizon_s = a.test.horizon_s;
    let flights = test_set(&model, &a.test)?;
    let traces = evaluate::traces(&model, &flights, true);
    let nc = model.n_classes();
    let metrics = evaluate::metrics_with(&model.rules(), &flights, &traces, nc, horizon_s);
    write_json(&a.out.join("metrics.json"), &metrics)?;
    report::evaluation_figures(&a.out, &model, &flights, &traces, &metrics)?;
    let cmd: Vec<String> = std::env::args().skip(1).collect();
    let md = report::report_md(
        &model,
        &metrics,
        "Evaluation report",
        &format!("damage-monitor {}", cmd.join(" ")),
    );
    write_atomically(&a.out.join("report.md"), |w| w.write_all(md.as_bytes()))?;
    outln!("{} flights (seed {}):", flights.len(), a.test.seed);
    outln!("{metrics}");
    // Every further rule on the same traces, one line each.
    for rule in rules.iter().skip(1) {
        let m = evaluate::metrics_within(rule, &flights, &traces, nc, horizon_s);
        let det: Vec<String> = m
            .detection_time_s
            .iter()
            .map(|(c, t)| format!("{c} {} at {:.3} s", t.n, t.mean))
            .collect();
        outln!(
            "rule {rule}: accuracy {:.4}, false negatives {}, false alarms {}; {}",
            m.accuracy,
            m.false_negatives,
            m.false_alarms,
            det.join(", ")
        );
    }
    outln!("wrote {}", a.out.display());
    Ok(0)
}

pub fn run_gate(a: &GateArgs) -> Result<u8> {
    use damage_monitor::model::file::Gated;
    use damage_monitor::model::gate::Gate;
    use damage_monitor::telemetry::Channel;
    use damage_monitor::train::{evaluate, report};
    let channel = Channel::from_name(&a.gate_channel).ok_or_else(|| {
        UsageError(format!(
            "--gate-channel `{}` is not a channel (one of {})",
            a.gate_channel,
            Channel::COMMANDS.map(|c| c.name()).join(", ")
        ))
    })?;
    if let Some(seed) = a.envelope_seed {
        let last = seed.wrapping_add(damage_monitor::train::envelope::STRATA as u64 - 1);
        if (0..damage_monitor::train::envelope::STRATA as u64)
            .any(|i| seed.wrapping_add(i) == a.test.seed)
        {
            bail!(UsageError(format!(
                "--envelope-seed {seed}: the envelope's flights (seeds {seed} to {last}) must not be the test set ({})",
                a.test.seed
            )));
        }
    }
    let gate = Gate {
        channel: channel.index() as u8,
        rise: a.rise,
        fall: a.fall.unwrap_or(a.rise),
    };
    if let Some(p) = gate.problem() {
        bail!(UsageError(format!("--gate-channel, --rise, --fall: {p}")));
    }
    let mut model = damage_monitor::model::load(Some(&a.calm))?.0;
    let rough = damage_monitor::model::load(Some(&a.rough))?.0;
    if model.gated.is_some() {
        bail!(UsageError(format!(
            "--calm {} is gated already; give its calm member's own file",
            a.calm.display()
        )));
    }
    model.gated = Some(Gated {
        gate,
        rough: Box::new(rough),
    });
    model.evaluation = None;
    if let Err(e) = model.validate() {
        bail!(UsageError(format!(
            "{} and {} cannot be joined: {e}",
            a.calm.display(),
            a.rough.display()
        )));
    }
    // A weight check the calm member's file brought is not the gated model's.
    model.weight_check = None;
    // The weight check's range and the envelope's limits are measured on flights as long as the
    // soak's nominal flights, or the test set's if longer: a longer flight wanders further.
    let long_s = a
        .test
        .duration_s
        .max(damage_monitor::train::weight::RANGE_FLIGHT_S);
    if let Some(seed) = a.weight_check_seed {
        // Fitted on one set's nominal flights and ranged on another's, both the test set's
        // air and design on seeds of their own.
        if seed == a.test.seed || seed.wrapping_add(1) == a.test.seed {
            bail!(UsageError(format!(
                "--weight-check-seed {seed}: the check's sets (seeds {seed} and {}) must not be the test set ({})",
                seed.wrapping_add(1),
                a.test.seed
            )));
        }
        let fit_set = test_set_seeded(&model, &a.test, seed, a.test.duration_s, false)?;
        let range_set = test_set_seeded(&model, &a.test, seed.wrapping_add(1), long_s, false)?;
        let f = damage_monitor::train::weight::fit(&model, &fit_set, &range_set)?;
        outln!(
            "weight check: S C_L = {:.4} + {:.5} alpha + {:.5} elevator + {:.5} throttle (ft^2; deg, %), {} windows, RMS error {:.1} %; nominal averages {:.1}-{:.1} lb over {} flights; range {:.1}-{:.1} lb",
            f.check.coef[0],
            f.check.coef[1],
            f.check.coef[2],
            f.check.coef[3],
            f.fit_windows,
            100.0 * f.fit_rms_relative,
            f.nominal_range_lb.0,
            f.nominal_range_lb.1,
            f.range_flights,
            f.check.min_lb,
            f.check.max_lb
        );
        model.weight_check = Some(f.check);
    }
    if let Some(seed) = a.envelope_seed {
        use damage_monitor::train::{dataset, envelope};
        let spec = test_spec(&model, &a.test, seed, long_s, true)?;
        let strata = envelope::strata(&spec);
        let sets = strata
            .iter()
            .map(dataset::simulate_set)
            .collect::<Result<Vec<_>, _>>()?;
        let fit = damage_monitor::train::pipeline::EnvelopeFit::default();
        let r = envelope::refit(&mut model, &sets, &fit)?;
        outln!(
            "envelope: {} nominal flights of {long_s} s, {} of them held OUT_OF_ENVELOPE (by either test) with the members' own limits; limits at the {} quantile times {}, the widest of the strata with {} of a member's windows:",
            r.flights,
            r.flights_flagged_before,
            fit.quantile,
            fit.margin,
            envelope::MIN_STRATUM_WINDOWS
        );
        for (i, (s, w)) in strata.iter().zip(&r.stratum_windows).enumerate() {
            let air = s.mix.and_then(|m| m.w20_kt).map_or_else(
                || "the test set's air".to_string(),
                |(a, b)| format!("W20 {a:.1}-{b:.1} kt"),
            );
            outln!(
                "  stratum {i}: seed {}, {} flights, {air}; windows per member {w:?}",
                s.seed,
                s.flights_per_class * damage_monitor::telemetry::DamageCase::ALL.len()
            );
        }
        for (m, f) in r.members.iter().enumerate() {
            if let Some(f) = f {
                outln!(
                    "  member {m}: {} windows; SPE {:.4} -> {:.4} (fitted {:.4}, stratum {:?}), T^2 {:.2} -> {:.2} (fitted {:.2}, stratum {:?}); windows beyond {:.3} % -> {:.3} %",
                    f.windows,
                    f.before[0],
                    f.after[0],
                    f.fitted[0],
                    f.from_stratum[0],
                    f.before[1],
                    f.after[1],
                    f.fitted[1],
                    f.from_stratum[1],
                    100.0 * f.beyond_before,
                    100.0 * f.beyond_after
                );
            }
        }
    }
    let flights = test_set(&model, &a.test)?;
    let traces = evaluate::traces(&model, &flights, true);
    let nc = model.n_classes();
    let metrics = evaluate::metrics_with(&model.rules(), &flights, &traces, nc, a.test.horizon_s);
    model.evaluation = Some(metrics.summary());
    write_atomically(&a.out, |w| w.write_all(&model.to_bytes()))?;
    let card_path = a.out.with_extension("json");
    let mut card = report::card(&model, &metrics);
    if let Some(g) = &mut card.gate {
        // The same test set through `evaluate`: the card's figures again.
        let mut cmd: Vec<String> = vec!["damage-monitor".into(), "evaluate".into()];
        // `--flag=value` as two words, so that each flag is matched.
        let mut args = std::env::args()
            .skip(2)
            .flat_map(|x| match x.split_once('=') {
                Some((f, v)) if f.starts_with("--") => vec![f.to_string(), v.to_string()],
                _ => vec![x],
            });
        while let Some(x) = args.next() {
            match x.as_str() {
                "--calm"
                | "--rough"
                | "--gate-channel"
                | "--rise"
                | "--fall"
                | "--weight-check-seed"
                | "--envelope-seed" => {
                    args.next();
                }
                "--out" => {
                    args.next();
                    cmd.extend(["--model".into(), a.out.display().to_string()]);
                    cmd.extend(["--out".into(), "DIR".into()]);
                }
                _ => cmd.push(x),
            }
        }
        let quoted: Vec<String> = cmd
            .into_iter()
            .map(|w| {
                if w.is_empty() || w.contains(|c: char| c.is_whitespace() || c == '\'') {
                    format!("'{}'", w.replace('\'', "'\\''"))
                } else {
                    w
                }
            })
            .collect();
        g.evaluated_with = quoted.join(" ");
    }
    write_json(&card_path, &card)?;
    outln!(
        "wrote {} and {} (gate on {} above {} / below {}; rough-air member {} components, {} nodes)",
        a.out.display(),
        card_path.display(),
        channel.name(),
        gate.rise,
        gate.fall,
        model.member(1).projection.n_components(),
        model.member(1).forest.n_nodes()
    );
    outln!("{} flights (seed {}):", flights.len(), a.test.seed);
    outln!("{metrics}");
    Ok(0)
}

pub fn run_export(a: &ExportArgs) -> Result<u8> {
    use damage_monitor::train::{export, pipeline};
    if a.flights_per_class == 0 {
        bail!(UsageError("--flights-per-class must be at least 1".into()));
    }
    let mut cfg = pipeline::TrainConfig::paper(a.seed);
    cfg.flights_per_class = a.flights_per_class;
    cfg.validation_flights_per_class = a.flights_per_class.div_ceil(2);
    cfg.test_flights_per_class = a.flights_per_class;
    let s = export::export_windows(&cfg, &a.out)?;
    outln!(
        "wrote {} training and {} test windows of {} features ({} PCA components: {}) to {}",
        s.train_windows,
        s.test_windows,
        s.n_features,
        s.n_components,
        s.n_components_source,
        s.out_dir.display()
    );
    Ok(0)
}

impl super::args::SetRealismArgs {
    /// The per-flight draws and the companion link these arguments ask for.
    fn parse(
        &self,
    ) -> Result<(
        Option<damage_monitor::train::dataset::Mix>,
        Option<damage_monitor::companion::Link>,
    )> {
        use damage_monitor::companion::{DEFAULT_JITTER_MS, Link};
        let companion = match self.attitude_hz {
            Some(hz) => {
                let mut link =
                    Link::with_rates(hz, self.position_hz, self.airspeed_hz, self.air_data_hz);
                link.jitter_ms = self.jitter_ms.unwrap_or(DEFAULT_JITTER_MS);
                link.latency_ms = self.latency_ms.unwrap_or(0.0);
                link.autopilot = self.autopilot.unwrap_or_default();
                link.air_data_estimated = self.aoa_ssa_estimated;
                if let Some(w) = self.wind_hz {
                    link.wind_hz = w;
                }
                let p = link.problems();
                if !p.is_empty() {
                    bail!(UsageError(format!("companion stream: {}", p.join("; "))));
                }
                Some(link)
            }
            None => None,
        };
        let any = self.mix_w20_kt.is_some()
            || self.mix_noise.is_some()
            || self.mix_latency_ms.is_some()
            || self.mix_turn_onset_share != 0.0;
        if !any {
            return Ok((None, companion));
        }
        let range = |flag: &str, v: &Option<String>, ex: &str| -> Result<Option<(f64, f64)>> {
            v.as_deref()
                .map(|s| parse_range_of(flag, s, ex))
                .transpose()
        };
        let share = self.mix_still_share;
        if !(share.is_finite() && (0.0..1.0).contains(&share)) {
            bail!(UsageError(format!(
                "--mix-still-share {share} must be at least 0 and below 1"
            )));
        }
        let mix = damage_monitor::train::dataset::Mix {
            w20_kt: range("--mix-w20-kt", &self.mix_w20_kt, "0:30")?,
            noise_scale: range("--mix-noise", &self.mix_noise, "0:2")?,
            latency_ms: range("--mix-latency-ms", &self.mix_latency_ms, "0:50")?,
            still_share: self.mix_still_share,
            top_share: 0.0,
            turn_onset_share: self.mix_turn_onset_share,
        };
        let p = mix.problems();
        if !p.is_empty() {
            bail!(UsageError(p.join("; ")));
        }
        Ok((Some(mix), companion))
    }
}

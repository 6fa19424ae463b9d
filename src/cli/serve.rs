//! The onboard commands: `serve`, `validate`, `score`, `replay`.

use std::sync::Arc;

use anyhow::Result;

use damage_monitor::config::{Clock, Config};
use damage_monitor::daemon;
use damage_monitor::model::{self, Model};
use damage_monitor::replay;

use super::args::{ClockArg, ReplayArgs, ScoreArgs, ServeArgs};
use super::{check_speed, interrupt_token, stream_frames, udpout};

/// The configuration (or the defaults) and the models it chooses among, in its order: the
/// model it names (or `model_override`, or the embedded defaults) and its alternatives for
/// other streams, each with where it came from.
fn load_config_and_models(
    config: Option<&std::path::Path>,
    model_override: Option<&std::path::Path>,
) -> Result<(Config, Vec<(Model, String)>)> {
    let config = match config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    let path = model_override.or(config.model.path.as_deref());
    let models = model::load_set(path, &config.model.alternatives)?;
    Ok((config, models))
}

pub fn run_validate(a: &ServeArgs) -> Result<u8> {
    let (config, models) = load_config_and_models(a.config.as_deref(), None)?;
    outln!(
        "config OK: listen {}, autopilot system {}, alert log {}",
        config.ingest.listen,
        config.ingest.autopilot_system_id,
        config.alerts.file.display()
    );
    for (k, (model, origin)) in models.iter().enumerate() {
        if models.len() > 1 {
            let p = config.pipeline(model)?;
            outln!(
                "model {k} ({origin}): for ATTITUDE{} at {:.0} Hz or more{}",
                if p.requires_commands() {
                    " and SERVO_OUTPUT_RAW"
                } else {
                    ""
                },
                p.needed_hz(),
                if k == 0 { " (preferred)" } else { "" }
            );
        }
        validate_model(model)?;
    }
    Ok(0)
}

fn validate_model(model: &Model) -> Result<()> {
    outln!(
        "model OK: {} Hz, {} s window, {} components ({} basis), {} trees, rule {} of {} s",
        model.sample_rate_hz,
        model.window_s,
        model.projection.n_components(),
        model.projection.precision_name(),
        model.forest.n_trees(),
        model.rule,
        model.tick_period_s
    );
    match &model.envelope {
        Some(e) => outln!(
            "envelope: OUT_OF_ENVELOPE after {} windows beyond SPE {:.4} or T2 {:.2}",
            e.ticks,
            e.spe_limit,
            e.t2_limit
        ),
        None => outln!("envelope: none (the model has no out-of-envelope test)"),
    }
    if let Some(w) = &model.weight_check {
        outln!(
            "weight check: OUT_OF_ENVELOPE also when the weight the flight implies, averaged over {} s, leaves {:.1}-{:.1} lb",
            w.time_constant_s,
            w.min_lb,
            w.max_lb
        );
    }
    if let Some(g) = &model.gated {
        outln!(
            "gated: the rough-air member ({} components, {} trees, rule {}) scores windows whose {} changes by more than {} per sample (RMS), until below {}",
            g.rough.projection.n_components(),
            g.rough.forest.n_trees(),
            g.rough.rule,
            g.gate.channel().map_or("?", |c| c.name()),
            g.gate.rise,
            g.gate.fall
        );
    }
    Ok(())
}

pub fn run_serve(a: &ServeArgs) -> Result<u8> {
    let (mut config, models) = load_config_and_models(a.config.as_deref(), None)?;
    match a.clock {
        Some(ClockArg::Wall) => config.scorer.clock = Clock::Wall,
        Some(ClockArg::Telemetry) => config.scorer.clock = Clock::Telemetry,
        None => {}
    }
    // Logs to stderr (journald under systemd); RUST_LOG-style level from DAMAGE_MONITOR_LOG.
    let level = std::env::var("DAMAGE_MONITOR_LOG")
        .ok()
        .and_then(|l| l.parse::<tracing::Level>().ok())
        .unwrap_or(tracing::Level::INFO);
    let _ = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_max_level(level)
        .with_ansi(false)
        .try_init();
    for (k, (m, origin)) in models.iter().enumerate() {
        tracing::info!(
            model = k,
            origin = %origin,
            grid_hz = m.sample_rate_hz,
            reads_commands = m.features.channels.commands(),
            "Model loaded (the first the stream's rates fit scores)"
        );
    }
    let models: Vec<Arc<Model>> = models.into_iter().map(|(m, _)| Arc::new(m)).collect();
    let shutdown = interrupt_token()?;
    let watchdog = sd_notify::watchdog_enabled();
    let mut last_ping = std::time::Instant::now();
    let report = daemon::run(
        &config,
        models,
        shutdown,
        |addr| {
            use damage_monitor::link::Endpoint;
            let shown = match config.ingest.listen.parse::<Endpoint>() {
                Ok(Endpoint::UdpIn(_)) => format!("udpin:{addr}"),
                Ok(Endpoint::TcpIn(_)) => format!("tcpin:{addr}"),
                _ => config.ingest.listen.clone(),
            };
            errln!(
                "damage-monitor: listening on {shown}, {:?} clock",
                config.scorer.clock
            );
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        },
        || {
            if let Some(w) = watchdog
                && last_ping.elapsed() >= w / 2
            {
                last_ping = std::time::Instant::now();
                let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
            }
        },
    );
    let r = report?;
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    errln!(
        "damage-monitor: stopped: {}",
        serde_json::to_string(&r).unwrap_or_default()
    );
    Ok(0)
}

/// The warnings `replay` and `score` give for a recording cut off mid-record (a crash): it is
/// read up to the cut; and for corrupt stretches inside it, skipped.
fn warn_if_cut(file: &std::path::Path, rec: &replay::Recording) {
    if rec.skipped_bytes > 0 {
        errln!(
            "warning: {}: {} bytes in {} places held no record (corrupt); skipped to where records start again",
            file.display(),
            rec.skipped_bytes,
            rec.resyncs
        );
    }
    if rec.truncated_tail_bytes > 0 {
        errln!(
            "warning: {}: the last {} bytes hold no whole record (cut off); ignored",
            file.display(),
            rec.truncated_tail_bytes
        );
    }
}

pub fn run_replay(a: &ReplayArgs) -> Result<u8> {
    let to = udpout(&a.to)?;
    check_speed(a.speed)?;
    let rec = replay::read_recording(&a.file, a.system_id, &a.rates.rates())?;
    warn_if_cut(&a.file, &rec);
    let span = rec.frames.last().map(|f| f.0).unwrap_or(0.0) - rec.frames[0].0;
    outln!(
        "replaying {} frames ({span:.1} s) from {} to udpout:{to} at {}x{}",
        rec.frames.len(),
        a.file.display(),
        a.speed,
        if a.repeat { ", looping" } else { "" }
    );
    let sent = stream_frames(&rec.frames, to, a.speed, a.repeat)?;
    outln!("sent {sent} frames");
    Ok(0)
}

pub fn run_score(a: &ScoreArgs) -> Result<u8> {
    let (config, models) = load_config_and_models(a.config.as_deref(), a.model.as_deref())?;
    let (mut models, origins): (Vec<Model>, Vec<String>) = models.into_iter().unzip();
    if let Some(r) = &a.rule {
        super::set_rule_all(&mut models, r)?;
    }
    let rec = replay::read_recording(&a.file, config.ingest.autopilot_system_id, &a.rates.rates())?;
    warn_if_cut(&a.file, &rec);
    let models: Vec<Arc<Model>> = models.into_iter().map(Arc::new).collect();
    let mut r =
        replay::score_frames_choosing(rec.frames.iter().map(|f| f.1.as_slice()), &models, &config)?;
    r.truncated_tail_bytes = rec.truncated_tail_bytes;
    r.skipped_bytes = rec.skipped_bytes;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(0);
    }
    outln!(
        "{}: {} frames, {} samples on the grid, {:.1} s of telemetry, {} ticks on the telemetry clock",
        a.file.display(),
        r.ingest.frames,
        r.ingest.samples,
        r.telemetry_s,
        r.ticks
    );
    if models.len() > 1 {
        let m = &models[r.model_in_use];
        outln!(
            "  scored with model {} ({}, {} Hz grid{}) after {} change(s) of model",
            r.model_in_use,
            origins[r.model_in_use],
            m.sample_rate_hz,
            if m.features.channels.commands() {
                ", the autopilot's commands"
            } else {
                ""
            },
            r.model_switches
        );
    }
    if models[r.model_in_use].gated.is_some() {
        outln!(
            "  gated: the rough-air member scored {} of {} windows, {} change(s) of member",
            r.rough_windows,
            r.windows_scored,
            r.member_switches
        );
    }
    for c in &r.states {
        outln!("  t={:9.3} s  {}", c.tick_t_s, c.state);
    }
    for al in &r.alerts {
        outln!(
            "  ALERT DAMAGE {} p={:.2} at telemetry t={:.3} s (tick {:.3} s)",
            al.class,
            al.probability,
            al.telemetry_t_s,
            al.tick_t_s
        );
    }
    if r.alerts.is_empty() {
        outln!("  no damage alert");
    }
    if let Some(src) = r.air_data.source {
        outln!(
            "  air data: {}{}",
            src.name(),
            match (src, r.air_data.wind) {
                (damage_monitor::ingest::AirDataSource::AoaSsa, _) => String::new(),
                (_, Some(w)) => format!(" (wind from {w})"),
                (_, None) => " (still air assumed: no wind estimate)".into(),
            }
        );
    }
    for d in &r.diagnosis {
        outln!("  telemetry: {d}");
    }
    outln!(
        "final state {}",
        r.final_state
            .map(|s| s.name())
            .unwrap_or("none (no telemetry)")
    );
    Ok(0)
}

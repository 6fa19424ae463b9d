//! The simulator's tools: `sim`, `survey`, `soak`, `bench`, `demo`.

use std::fs;
use std::sync::Arc;

use anyhow::{Result, bail};

use damage_monitor::sim::{self, DesignPoint};
use damage_monitor::telemetry::{Channel, DamageCase};

use super::args::{BenchArgs, DemoArgs, SimArgs, SoakArgs, SurveyArgs};
use super::{
    UsageError, check_output_path, check_speed, interrupt_token, stream_frames, udpout,
    write_atomically, write_json,
};

fn print_design(d: &DesignPoint) -> Result<()> {
    outln!("design point:");
    for (inp, v) in sim::design::INPUTS.iter().zip(d.to_array()) {
        outln!("  {:<20} {v:.4}", inp.name);
    }
    Ok(())
}

/// A closed-loop flight's bank against the autopilot's bank demand, every class, into `path`.
fn draw_bank(
    path: &std::path::Path,
    runs: &[(DamageCase, damage_monitor::telemetry::Flight)],
    commands: &[Vec<sim::Commands>],
) -> Result<()> {
    use damage_monitor::plot::{Series, class_color, lines};
    let names: Vec<String> = runs
        .iter()
        .flat_map(|(d, _)| [format!("{} bank", d.name()), format!("{} demand", d.name())])
        .collect();
    let mut series = Vec::new();
    for (k, ((d, f), c)) in runs.iter().zip(commands).enumerate() {
        let every = (f.rate_hz / 20.0).round().max(1.0) as usize;
        let pts = |v: &dyn Fn(usize) -> Option<f64>| -> Vec<(f64, f64)> {
            (0..f.samples.len())
                .step_by(every)
                .filter_map(|i| v(i).map(|y| (f.time_s(i), y)))
                .collect()
        };
        series.push(Series {
            label: &names[2 * k],
            color: class_color(*d),
            points: pts(&|i| Some(f.samples[i][Channel::Roll.index()])),
        });
        // The demand only for the undamaged flight, or the figure is all lines.
        if *d == DamageCase::Nominal {
            series.push(Series {
                label: &names[2 * k + 1],
                color: plotters::style::RGBColor(150, 150, 150),
                points: pts(&|i| c.get(i).and_then(|c| c.bank_demand_deg)),
            });
        }
    }
    draw_png(path, |tmp| {
        lines(
            tmp,
            "Bank and the autopilot's bank demand",
            "time (s)",
            "bank (deg)",
            &series,
        )
    })
}

/// Draw into a temporary file beside `path` and rename it into place, so a failed drawing
/// leaves no half-written figure.
fn draw_png<E: std::error::Error + Send + Sync + 'static>(
    path: &std::path::Path,
    draw: impl FnOnce(&std::path::Path) -> std::result::Result<(), E>,
) -> Result<()> {
    let special = damage_monitor::outfile::is_special(path);
    let tmp = if special {
        // A device or a pipe is copied into, never renamed over (`damage_monitor::outfile`).
        std::env::temp_dir().join(format!("damage-monitor-figure-{}.png", std::process::id()))
    } else {
        path.with_extension(format!("tmp{}.png", std::process::id()))
    };
    let drawn = draw(&tmp).map_err(anyhow::Error::from).and_then(|()| {
        if special {
            let copied = fs::copy(&tmp, path).map(|_| ());
            let _ = fs::remove_file(&tmp);
            copied.map_err(anyhow::Error::from)
        } else {
            fs::rename(&tmp, path).map_err(anyhow::Error::from)
        }
    });
    if let Err(e) = drawn {
        let _ = fs::remove_file(&tmp);
        return Err(e.context(format!("cannot draw {}", path.display())));
    }
    Ok(())
}

pub fn run_sim(a: &SimArgs) -> Result<u8> {
    if a.out.is_none() && a.plot.is_none() && a.tlog.is_none() && a.to.is_none() {
        bail!(UsageError(
            "nothing to do: give --out FLIGHT.csv, --tlog FLIGHT.tlog, --to udpout:HOST:PORT and/or --plot FIG.png".into()
        ));
    }
    let to = a.to.as_deref().map(udpout).transpose()?;
    check_speed(a.speed)?;
    let spec = a.spec(a.damage)?;
    let run = sim::simulate(&spec)?;
    print_design(&spec.design)?;
    let t = &run.trim;
    outln!(
        "trim: TAS {:.2} kt (design {:.2} kt), alpha {:.3} deg (initial {:.3}), theta {:.3} deg, elevator {:.3} deg, aileron {:.3} deg, rudder {:.3} deg, throttle {:.2} %, turn rate {:.3} deg/s, residual {:.1e}",
        t.tas_kt,
        t.design_tas_kt,
        t.alpha_deg,
        t.alpha0_deg,
        t.theta_deg,
        t.elevator_deg,
        t.aileron_deg,
        t.rudder_deg,
        t.throttle_pct,
        t.turn_rate_dps,
        t.residual_max
    );
    if let Some(m) = &spec.mission {
        use damage_monitor::sim::mission::Maneuver;
        let count = |p: fn(&Maneuver) -> bool| m.segments.iter().filter(|s| p(&s.maneuver)).count();
        outln!(
            "mission: {} segments ({} straight, {} turns left, {} right, {} climbs, {} descents), airspeed {:.0}-{:.0} kt; damage at {:.2} s",
            m.segments.len(),
            count(|k| matches!(k, Maneuver::Straight)),
            count(|k| matches!(k, Maneuver::Turn { bank_deg } if *bank_deg < 0.0)),
            count(|k| matches!(k, Maneuver::Turn { bank_deg } if *bank_deg > 0.0)),
            count(|k| matches!(k, Maneuver::Climb { gamma_deg } if *gamma_deg > 0.0)),
            count(|k| matches!(k, Maneuver::Climb { gamma_deg } if *gamma_deg < 0.0)),
            m.segments
                .iter()
                .map(|s| s.tas_kt)
                .fold(f64::INFINITY, f64::min),
            m.segments.iter().map(|s| s.tas_kt).fold(0.0, f64::max),
            spec.onset_s
        );
    }
    let f = &run.flight;
    let last = f.samples.last().copied().unwrap_or_default();
    outln!(
        "{}: {} samples at {} Hz over {} s; at the end: roll {:.1} deg, alpha {:.1} deg, beta {:.1} deg, altitude {:.1} ft",
        spec.damage,
        f.samples.len(),
        f.rate_hz,
        f.duration_s(),
        last[Channel::Roll.index()],
        last[Channel::Alpha.index()],
        last[Channel::Beta.index()],
        last[Channel::Altitude.index()]
    );
    if let Some(out) = &a.out {
        write_atomically(out, |w| f.write_csv(w))?;
        outln!("wrote {}", out.display());
    }
    if a.tlog.is_some() || to.is_some() {
        // Closed loop at the simulator's rate, the stream is a companion computer's (and
        // carries the autopilot's commands); otherwise, too, when jitter or latency is asked for.
        let full_rate = (f.rate_hz - sim::SIM_RATE_HZ).abs() < 1e-9;
        let companion = a.jitter_ms.is_some()
            || a.latency_ms.is_some()
            || a.autopilot.is_some()
            || a.wind_hz.is_some()
            || a.aoa_ssa_estimated
            || a.rates.air_data_hz == Some(0.0);
        let frames = if companion || (spec.mission.is_some() && full_rate) {
            use damage_monitor::companion::{self, DEFAULT_JITTER_MS, Link};
            let r = a.rates.rates();
            let mut link = Link::with_rates(
                r.attitude_hz.unwrap_or(f.rate_hz),
                r.position_hz,
                r.airspeed_hz,
                r.air_data_hz,
            );
            link.jitter_ms = a.jitter_ms.unwrap_or(DEFAULT_JITTER_MS);
            link.latency_ms = a.latency_ms.unwrap_or(0.0);
            link.autopilot = a.autopilot.unwrap_or_default();
            link.air_data_estimated = a.aoa_ssa_estimated;
            if let Some(w) = a.wind_hz {
                link.wind_hz = w;
            }
            match &spec.mission {
                Some(_) => companion::frames_with_servos(&run, &link, a.seed),
                None => companion::frames(&run, &link, a.seed),
            }
            .map_err(|e| UsageError(e.to_string()))?
        } else {
            damage_monitor::replay::autopilot_frames(f, &a.rates.rates(), 1, 0.0)
                .map_err(UsageError)?
        };
        if let Some(path) = &a.tlog {
            use damage_monitor::tlog;
            // Receive timestamps as if the flight were recorded now.
            let t0 = tlog::now_us();
            write_atomically(path, |w| {
                let mut t = tlog::Writer::new(w);
                for (ts, fr) in &frames {
                    t.record(t0 + (ts * 1e6).round() as u64, fr)?;
                }
                Ok(())
            })?;
            outln!("wrote {} ({} frames)", path.display(), frames.len());
        }
        if let Some(to) = to {
            let sent = stream_frames(&frames, to, a.speed, false)?;
            outln!("sent {sent} frames to udpout:{to}");
        }
    }
    if let Some(plot) = &a.plot {
        let mut runs = Vec::new();
        let mut commands = Vec::new();
        for d in DamageCase::ALL {
            let r = sim::simulate(&a.spec(d)?)?;
            runs.push((d, r.flight));
            commands.push(r.commands);
        }
        if spec.mission.is_some() {
            let bank = plot.with_file_name(format!(
                "{}-bank.png",
                plot.file_stem().unwrap_or_default().to_string_lossy()
            ));
            draw_bank(&bank, &runs, &commands)?;
            outln!("wrote {}", bank.display());
        }
        draw_png(plot, |tmp| {
            damage_monitor::plot::trajectories(tmp, &runs, spec.onset_s)
        })?;
        outln!("wrote {}", plot.display());
    }
    Ok(0)
}

pub fn run_soak(a: &SoakArgs) -> Result<u8> {
    use damage_monitor::soak::{self, SoakConfig};
    if !(a.duration_s.is_finite() && a.duration_s > 0.0) {
        bail!(UsageError(format!(
            "--duration-s {} must be positive",
            a.duration_s
        )));
    }
    if !(a.nominal_hours.is_finite() && a.nominal_hours >= 0.0) {
        bail!(UsageError(format!(
            "--nominal-hours {} must be 0 or more",
            a.nominal_hours
        )));
    }
    // The report is written at the end: a path it cannot take fails now, not after the soak.
    check_output_path("--report", &a.report)?;
    // The daemon's models: the file given, or the embedded defaults it chooses among.
    let set = match &a.model {
        Some(p) => vec![(
            damage_monitor::model::Model::load(p)
                .map_err(|e| UsageError(format!("model {}: {e}", p.display())))?,
            p.display().to_string(),
        )],
        None => damage_monitor::model::load_set(None, &[])?,
    };
    let name = set
        .iter()
        .map(|(_, n)| n.as_str())
        .collect::<Vec<_>>()
        .join(", ");
    let mut models: Vec<damage_monitor::model::Model> = set.into_iter().map(|(m, _)| m).collect();
    // The model a closed-loop soak's default rate is taken from: the first that reads the
    // commands the closed-loop stream carries, else the first.
    let pick = models
        .iter()
        .position(|m| m.features.channels.commands())
        .unwrap_or(0);
    if let Some(r) = a.rule.as_deref() {
        super::set_rule_all(&mut models, r)?;
    }
    let model = &models[pick];
    if a.rule.is_some()
        && model.gated.is_some()
        && matches!(a.scenario, super::args::Scenario::ClosedLoop)
    {
        bail!(UsageError(
            "--rule: the closed-loop soak's model is the gated flight model, whose members keep their own rules (give --model for another)".into()
        ));
    }
    let rule = a
        .rule
        .as_deref()
        .map(|r| super::parse_rule("--rule", r))
        .transpose()?;
    let base = match a.scenario {
        super::args::Scenario::Paper => {
            if a.attitude_hz.is_some() || a.air_data_hz.is_some() || a.autopilot.is_some() {
                bail!(UsageError(
                    "--attitude-hz, --air-data-hz and --autopilot are for --scenario closed-loop (the paper's soak sends every message at 200 Hz)".into()
                ));
            }
            SoakConfig::default()
        }
        super::args::Scenario::ClosedLoop => {
            let hz = a.attitude_hz.unwrap_or(model.sample_rate_hz);
            if !(hz.is_finite() && (0.5..=sim::SIM_RATE_HZ).contains(&hz)) {
                bail!(UsageError(format!(
                    "--attitude-hz {hz} must be 0.5 to {} Hz",
                    sim::SIM_RATE_HZ
                )));
            }
            let autopilot = a.autopilot.unwrap_or_default();
            let air = a.air_data_hz.unwrap_or(hz);
            if autopilot == damage_monitor::replay::Autopilot::Px4 && a.air_data_hz.is_some() {
                bail!(UsageError(
                    "--air-data-hz is for the ArduPilot set (PX4 sends no AOA_SSA)".into()
                ));
            }
            if !(air == 0.0 || (air.is_finite() && (0.5..=sim::SIM_RATE_HZ).contains(&air))) {
                bail!(UsageError(format!(
                    "--air-data-hz {air} must be 0 (not sent) or 0.5 to {} Hz",
                    sim::SIM_RATE_HZ
                )));
            }
            SoakConfig::closed_loop_from(hz, air, autopilot)
        }
    };
    let cfg = SoakConfig {
        duration_s: a.duration_s,
        seed: a.seed,
        turbulence: a.realism.turbulence,
        sensor_noise: a.realism.noise().0,
        noise_scale: a.realism.noise().1,
        burn_cpu: !a.no_burn,
        nominal_hours: a.nominal_hours,
        model_path: a.model.clone(),
        rule,
        ..base
    };
    let shutdown = interrupt_token()?;
    outln!(
        "soak: {} s of live {} flights over loopback{}, then {} h of nominal flight on the telemetry clock; model {name}",
        a.duration_s,
        match cfg.scenario {
            soak::SoakScenario::Paper => "open-loop".to_string(),
            soak::SoakScenario::ClosedLoop {
                attitude_hz,
                air_data_hz,
                autopilot,
            } => format!(
                "closed-loop ({attitude_hz} Hz, {}{})",
                autopilot.name(),
                if air_data_hz == 0.0 {
                    ", derived air data"
                } else {
                    ""
                }
            ),
        },
        if cfg.burn_cpu {
            " with a core burning"
        } else {
            ""
        },
        a.nominal_hours
    );
    let mut r = soak::run(
        &cfg,
        &damage_monitor::config::Config::default(),
        models.into_iter().map(std::sync::Arc::new).collect(),
        &shutdown,
        |n, t| {
            if n % 5 == 0 {
                errln!("  {n} flights, {t:.0} s");
            }
        },
    )?;
    r.model = name;
    write_json(&a.report, &r)?;
    outln!(
        "flights {}, damage events {}, detected {}, missed {}, misclassified {}, false alarms {}; detection median {:.3} s, max {:.3} s",
        r.flights,
        r.damage_events,
        r.detected,
        r.missed,
        r.misclassified,
        r.false_alarms,
        r.detection_s.median,
        r.detection_s.max
    );
    outln!(
        "ticks {}, overruns {}, compute median/p99/max {:.1}/{:.1}/{:.1} us, lateness median/p99/max {:.1}/{:.1}/{:.1} us",
        r.ticks,
        r.overruns,
        r.tick_compute_us.median,
        r.tick_compute_us.p99,
        r.tick_compute_us.max,
        r.tick_lateness_us.median,
        r.tick_lateness_us.p99,
        r.tick_lateness_us.max
    );
    outln!(
        "datagrams sent {}, received {}, ring drops {}, rss {} -> {} KiB",
        r.datagrams_sent,
        r.datagrams_received,
        r.ring_drops,
        r.rss_kib.start,
        r.rss_kib.end
    );
    outln!(
        "nominal: {} flights, {:.2} monitored hours, {} false alarms ({:.3} per flight hour), {:.0} s",
        r.nominal.flights,
        r.nominal.monitored_hours,
        r.nominal.false_alarms,
        r.nominal.false_alarms_per_flight_hour,
        r.nominal.wall_s
    );
    if r.nominal.windows_scored > 0 {
        outln!(
            "nominal envelope: {} of {} windows outside ({:.3} %; {} by the implied weight), {} flights OUT_OF_ENVELOPE",
            r.nominal.outside_windows,
            r.nominal.windows_scored,
            100.0 * r.nominal.outside_windows as f64 / r.nominal.windows_scored as f64,
            r.nominal.weight_outside_windows,
            r.nominal.out_of_envelope_flights
        );
    }
    outln!("wrote {}", a.report.display());
    if r.failures.is_empty() {
        outln!("soak passed");
        Ok(0)
    } else {
        for f in &r.failures {
            outln!("FAIL: {f}");
        }
        Ok(1)
    }
}

pub fn run_survey(a: &SurveyArgs) -> Result<u8> {
    use super::args::Scenario;
    let points = a.points.unwrap_or(
        match (a.scenario, a.signatures || a.air_data || a.responses) {
            (Scenario::Paper, _) => 600,
            (Scenario::ClosedLoop, false) => 30,
            (Scenario::ClosedLoop, true) => 20,
        },
    );
    if points == 0 {
        bail!(UsageError("--points must be at least 1".into()));
    }
    if a.signatures {
        if a.scenario != Scenario::ClosedLoop {
            bail!(UsageError(
                "--signatures needs --scenario closed-loop".into()
            ));
        }
        out!("{}", sim::signatures::measure(points, a.seed)?);
        return Ok(0);
    }
    if a.responses {
        if a.scenario != Scenario::ClosedLoop {
            bail!(UsageError(
                "--responses needs --scenario closed-loop".into()
            ));
        }
        #[cfg(feature = "train")]
        {
            use damage_monitor::train::separability::Angles;
            out!(
                "{}",
                damage_monitor::train::separability::measure(
                    points,
                    a.seed,
                    damage_monitor::train::separability::FitInputs {
                        airflow: a.response_airflow,
                        angles: match (a.derived_air_data, a.accelerometer) {
                            (true, _) => Angles::Derived,
                            (false, Some(noise_mps2)) => {
                                if !(noise_mps2.is_finite() && (0.0..=10.0).contains(&noise_mps2)) {
                                    bail!(UsageError(format!(
                                        "--accelerometer {noise_mps2}: the noise must be 0 to 10 m/s^2"
                                    )));
                                }
                                let lowpass_hz = a.accelerometer_lowpass_hz;
                                if !(lowpass_hz.is_finite() && (0.0..=25.0).contains(&lowpass_hz)) {
                                    bail!(UsageError(format!(
                                        "--accelerometer-lowpass-hz {lowpass_hz}: the corner must be 0 (none) to 25 Hz, the 50 Hz grid's Nyquist rate"
                                    )));
                                }
                                Angles::Accelerometer {
                                    noise_mps2,
                                    lowpass_hz,
                                }
                            }
                            (false, None) => Angles::Vanes,
                        },
                    },
                )?
            );
            return Ok(0);
        }
        #[cfg(not(feature = "train"))]
        bail!(UsageError(
            "--responses needs a build with the `train` feature".into()
        ));
    }
    if a.air_data {
        if a.scenario != Scenario::ClosedLoop {
            bail!(UsageError("--air-data needs --scenario closed-loop".into()));
        }
        out!(
            "{}",
            damage_monitor::companion::air_data_errors(points, a.seed, 60.0)?
        );
        return Ok(0);
    }
    match a.scenario {
        Scenario::Paper => outln!("{}", sim::survey::survey(points, a.seed)?),
        Scenario::ClosedLoop => out!("{}", sim::closed_loop::survey(points, a.seed)?),
    }
    Ok(0)
}

pub fn run_bench(a: &BenchArgs) -> Result<u8> {
    use damage_monitor::bench::{self, BenchOptions};
    let (model, _) = damage_monitor::model::load(a.model.as_deref())?;
    let report = bench::run(
        Arc::new(model),
        &BenchOptions {
            ticks: a.ticks,
            seconds: a.seconds,
            gap_seconds: a.gap_seconds,
            scorer_cpu: a.scorer_cpu,
            realtime_priority: a.realtime_priority,
            prewarm_us: a.prewarm_us,
        },
    )?;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        out!("{report}");
    }
    Ok(0)
}

pub fn run_demo(a: &DemoArgs) -> Result<u8> {
    use damage_monitor::demo::{self, DemoOptions};
    // The daemon's defaults, which it chooses among by the stream.
    let models = damage_monitor::model::load_set(None, &[])?
        .into_iter()
        .map(|(m, n)| (Arc::new(m), n))
        .collect();
    let out = std::sync::Mutex::new(std::io::stdout());
    let report = demo::run(
        models,
        &DemoOptions {
            speed: a.speed,
            seed: a.seed,
        },
        &out,
    )?;
    outln!("{report}");
    Ok(0)
}

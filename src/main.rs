//! The `damage-monitor` command line: thin wrappers over the library's entry points.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};

use damage_monitor::sim::{self, DamageCase, DesignPoint, FlightSpec, Intensity};
use damage_monitor::telemetry::Channel;

/// Exit code for a bad command line, configuration or model (sysexits EX_USAGE), so systemd
/// does not restart a service that cannot start.
const EX_USAGE: u8 = 64;

#[derive(Parser)]
#[command(
    name = "damage-monitor",
    version,
    about = "Real-time in-flight damage detection for the NASA Generic Transport Model"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate one flight of the paper's experiment and write its 13 channels as CSV.
    Sim(SimArgs),
    /// Run the main job on embedded defaults: one simulated flight per class, and what happened.
    Demo(DemoArgs),
    /// Fly a Latin hypercube of design points in every class and summarise the trims and the
    /// damage signatures.
    Survey(SurveyArgs),
}

#[derive(clap::Args)]
struct SimArgs {
    /// Damage class: nominal, wing, elevator, stabilizer, rudder or tail.
    #[arg(long, default_value = "nominal")]
    damage: DamageCase,
    /// Seed of the design point (the same seed gives the same design point for every class).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Damage onset, seconds from the start.
    #[arg(long, default_value_t = 5.0, allow_negative_numbers = true)]
    onset_s: f64,
    /// Flight length, seconds.
    #[arg(long, default_value_t = 8.0, allow_negative_numbers = true)]
    duration_s: f64,
    /// Output sample rate, Hz (must divide 200).
    #[arg(long, default_value_t = 200.0)]
    rate_hz: f64,
    /// Dryden turbulence: none, light or moderate.
    #[arg(long, default_value = "none")]
    turbulence: Intensity,
    /// Add sensor noise with the GTM 1-sigma values.
    #[arg(long)]
    sensor_noise: bool,
    /// Where to write the flight CSV.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Draw the nominal and the five damaged trajectories from this design point (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
}

#[derive(clap::Args)]
struct DemoArgs {
    /// Seed of the design point.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(clap::Args)]
struct SurveyArgs {
    /// Number of design points.
    #[arg(long, default_value_t = 600)]
    points: usize,
    /// Seed of the Latin hypercube.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn spec_of(a: &SimArgs, damage: DamageCase) -> FlightSpec {
    let mut spec = FlightSpec::paper(DesignPoint::from_seed(a.seed), damage);
    spec.onset_s = a.onset_s;
    spec.duration_s = a.duration_s;
    spec.rate_hz = a.rate_hz;
    spec.turbulence = a.turbulence;
    spec.sensor_noise = a.sensor_noise;
    spec.noise_seed = a.seed;
    spec
}

/// Write `bytes` to `path` through a temporary file in the same directory and a rename, so a
/// failure never leaves a half-written file behind.
fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file path", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> std::io::Result<()> {
        let f = fs::File::create(&tmp)?;
        let mut w = BufWriter::new(f);
        write(&mut w)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot write {}", path.display()));
    }
    Ok(())
}

fn print_design(d: &DesignPoint) {
    println!("design point:");
    for (inp, v) in sim::design::INPUTS.iter().zip(d.to_array()) {
        println!("  {:<20} {v:.4}", inp.name);
    }
}

fn run_sim(a: &SimArgs) -> Result<u8> {
    if a.out.is_none() && a.plot.is_none() {
        bail!(UsageError(
            "nothing to do: give --out FLIGHT.csv and/or --plot FIG.png".into()
        ));
    }
    let spec = spec_of(a, a.damage);
    let run = sim::simulate(&spec).map_err(|e| UsageError(e.to_string()))?;
    print_design(&spec.design);
    let t = &run.trim;
    println!(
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
    let f = &run.flight;
    let last = f.samples.last().copied().unwrap_or_default();
    println!(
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
        println!("wrote {}", out.display());
    }
    if let Some(plot) = &a.plot {
        let mut runs = Vec::new();
        for d in DamageCase::ALL {
            let r = sim::simulate(&spec_of(a, d)).map_err(|e| UsageError(e.to_string()))?;
            runs.push((d, r.flight));
        }
        let tmp = plot.with_extension(format!("tmp{}.png", std::process::id()));
        let drawn = damage_monitor::plot::trajectories(&tmp, &runs, spec.onset_s)
            .map_err(anyhow::Error::from)
            .and_then(|()| fs::rename(&tmp, plot).map_err(anyhow::Error::from));
        if let Err(e) = drawn {
            let _ = fs::remove_file(&tmp);
            return Err(e.context(format!("cannot draw {}", plot.display())));
        }
        println!("wrote {}", plot.display());
    }
    Ok(0)
}

fn run_demo(a: &DemoArgs) -> Result<u8> {
    let design = DesignPoint::from_seed(a.seed);
    print_design(&design);
    let nominal = sim::simulate(&FlightSpec::paper(design, DamageCase::Nominal))?;
    println!(
        "{:<11} {:>9} {:>9} {:>9} {:>9} {:>12}",
        "class", "roll@8s", "alpha@8s", "beta@8s", "p_min", "dev@8s (m)"
    );
    for d in DamageCase::ALL {
        let r = sim::simulate(&FlightSpec::paper(design, d))?;
        let f = &r.flight;
        let last = f.samples.last().copied().unwrap_or_default();
        let p_min = f
            .column(Channel::P)
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        let dev = damage_monitor::telemetry::end_distance_m(&nominal.flight, f);
        println!(
            "{:<11} {:>9.1} {:>9.2} {:>9.2} {:>9.1} {:>12.1}",
            d.name(),
            last[Channel::Roll.index()],
            last[Channel::Alpha.index()],
            last[Channel::Beta.index()],
            p_min,
            dev
        );
    }
    Ok(0)
}

/// An error caused by the user's input: exit code 64.
#[derive(Debug)]
struct UsageError(String);

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { EX_USAGE } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let result = match &cli.command {
        Command::Sim(a) => run_sim(a),
        Command::Demo(a) => run_demo(a),
        Command::Survey(a) => {
            if a.points == 0 {
                Err(UsageError("--points must be at least 1".into()).into())
            } else {
                sim::survey::survey(a.points, a.seed)
                    .map(|s| {
                        println!("{s}");
                        0
                    })
                    .map_err(anyhow::Error::from)
            }
        }
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(EX_USAGE)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

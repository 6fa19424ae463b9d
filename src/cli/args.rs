//! The command line's arguments (clap derive): one struct per subcommand. The simulator's
//! and the trainer's commands exist only in the builds that have those features.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[cfg(feature = "sim")]
use damage_monitor::sim::{DT, DesignPoint, FlightSpec, Intensity, SimError};
#[cfg(feature = "sim")]
use damage_monitor::telemetry::DamageCase;

#[derive(Parser)]
#[command(
    name = "damage-monitor",
    version,
    about = "Real-time in-flight damage detection for the NASA Generic Transport Model"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Simulate one flight of the paper's experiment and write its 13 channels as CSV.
    #[cfg(feature = "sim")]
    Sim(SimArgs),
    /// Run the main job on embedded defaults: the daemon in-process on loopback, one simulated
    /// flight per class streamed to it as MAVLink in real time, each alert as it arrives.
    #[cfg(feature = "sim")]
    Demo(DemoArgs),
    /// Run the monitoring daemon.
    Serve(ServeArgs),
    /// Measure the scorer tick on this computer: alone, and inside the daemon while it ingests
    /// 200 Hz MAVLink telemetry on loopback.
    #[cfg(feature = "sim")]
    Bench(BenchArgs),
    /// Check a configuration and its model; print every problem (exit 64 on any).
    Validate(ServeArgs),
    /// Train a model with the paper's protocol and write it with its model card (.json beside it).
    #[cfg(feature = "train")]
    Train(Box<TrainArgs>),
    /// Evaluate a model tick by tick on a fresh test set: report.md, metrics.json and figures.
    #[cfg(feature = "train")]
    Evaluate(EvaluateArgs),
    /// Join a calm-air and a rough-air model into one that chooses between them by the
    /// autopilot's command activity, evaluate it and write it with its card.
    #[cfg(feature = "train")]
    Gate(GateArgs),
    /// Fly a Latin hypercube of design points in every class and summarise the trims and the
    /// damage signatures.
    #[cfg(feature = "sim")]
    Survey(SurveyArgs),
    /// Send a recorded flight (.tlog or the simulator's .csv) to a UDP address, paced by its
    /// timestamps.
    Replay(ReplayArgs),
    /// Score a recorded flight offline on the telemetry clock, through the daemon's own ingest
    /// and scorer: the decisions `serve` makes when the same frames arrive live.
    Score(ScoreArgs),
    /// Write the training windows of the paper's protocol (raw features before the PCA, with
    /// labels) and the test windows as .npy, with meta.json, for the peer comparison in
    /// benches/peers/.
    #[cfg(feature = "train")]
    ExportWindows(ExportArgs),
    /// Soak the daemon: back-to-back simulated flights over loopback for a long stretch with a
    /// core burning, then hours of nominal flight on the telemetry clock; writes a JSON report
    /// and exits 1 if it falls short of the soak's bounds.
    #[cfg(feature = "sim")]
    Soak(SoakArgs),
}

#[derive(clap::Args)]
pub struct RatesArgs {
    /// ATTITUDE rate, Hz (default: the flight's sample rate).
    #[arg(long)]
    pub attitude_hz: Option<f64>,
    /// GLOBAL_POSITION_INT rate, Hz (default: the flight's sample rate).
    #[arg(long)]
    pub position_hz: Option<f64>,
    /// VFR_HUD rate, Hz (default: the flight's sample rate).
    #[arg(long)]
    pub airspeed_hz: Option<f64>,
    /// AOA_SSA rate, Hz (default: the flight's sample rate).
    #[arg(long)]
    pub air_data_hz: Option<f64>,
}

impl RatesArgs {
    pub fn rates(&self) -> damage_monitor::replay::Rates {
        damage_monitor::replay::Rates {
            attitude_hz: self.attitude_hz,
            position_hz: self.position_hz,
            airspeed_hz: self.airspeed_hz,
            air_data_hz: self.air_data_hz,
        }
    }
}

/// The air and the sensors of simulated flights.
#[cfg(feature = "sim")]
#[derive(clap::Args)]
pub struct RealismArgs {
    /// Turbulence: none; MIL-F-8785C light (W20 15 kt), moderate (30), severe (45) or a W20 in kt,
    /// with rotary gusts; or NASA's presets nasa-light, nasa-moderate.
    #[arg(long, default_value = "none")]
    pub turbulence: Intensity,
    /// Sensor noise (the GTM 1-sigma values).
    #[arg(long)]
    pub sensor_noise: bool,
    /// Sensor noise at this multiple of the GTM 1-sigma values, 0 to 5 (0: none; implies
    /// --sensor-noise, which is 1).
    #[arg(long)]
    pub noise_scale: Option<f64>,
}

#[cfg(feature = "sim")]
impl RealismArgs {
    /// Whether there is sensor noise, and its scale.
    pub fn noise(&self) -> (bool, f64) {
        (
            self.sensor_noise || self.noise_scale.is_some_and(|s| s > 0.0),
            self.noise_scale.unwrap_or(1.0),
        )
    }
}

/// Realism drawn per flight of a set, and the telemetry as a companion computer receives it.
#[cfg(feature = "train")]
#[derive(clap::Args)]
pub struct SetRealismArgs {
    /// Draw each flight's MIL-F-8785C W20 uniformly in A:B kt, e.g. 0:30 (overrides
    /// --turbulence; below 0.5 kt: still air).
    #[arg(long)]
    pub mix_w20_kt: Option<String>,
    /// With --mix-w20-kt, fly this share of the flights in still air, e.g. 0.25 (the rest draw
    /// W20 in the range).
    #[arg(long, requires = "mix_w20_kt", default_value_t = 0.0)]
    pub mix_still_share: f64,
    /// Closed loop with an onset range: strike this share of the flights within the time their
    /// mission spends turning, e.g. 0.5 (a mission turns about a sixth of its time).
    #[arg(long, default_value_t = 0.0)]
    pub mix_turn_onset_share: f64,
    /// Draw each flight's sensor-noise scale uniformly in A:B, e.g. 0:2 (overrides
    /// --sensor-noise and --noise-scale).
    #[arg(long)]
    pub mix_noise: Option<String>,
    /// Draw each flight's link latency uniformly in A:B ms, e.g. 0:50 (with --attitude-hz).
    #[arg(long, requires = "attitude_hz")]
    pub mix_latency_ms: Option<String>,
    /// Receive each flight as a companion computer does: simulated at 200 Hz, sent as
    /// ATTITUDE at this rate (and the other messages at theirs), with jitter, and resampled onto
    /// the model's grid by the daemon's own ingest.
    #[arg(long)]
    pub attitude_hz: Option<f64>,
    /// GLOBAL_POSITION_INT rate, Hz (default: --attitude-hz).
    #[arg(long, requires = "attitude_hz")]
    pub position_hz: Option<f64>,
    /// VFR_HUD rate, Hz (default: --attitude-hz).
    #[arg(long, requires = "attitude_hz")]
    pub airspeed_hz: Option<f64>,
    /// AOA_SSA rate, Hz (default: --attitude-hz); 0: not sent, so that the daemon's ingest
    /// derives alpha and sideslip from ground velocity, attitude and wind.
    #[arg(long, requires = "attitude_hz")]
    pub air_data_hz: Option<f64>,
    /// Whose message set the stream is: ardupilot, or px4 (no AOA_SSA: derived air data).
    #[arg(long, requires = "attitude_hz")]
    pub autopilot: Option<damage_monitor::replay::Autopilot>,
    /// WIND (PX4: WIND_COV) rate, Hz (default 2).
    #[arg(long, requires = "attitude_hz")]
    pub wind_hz: Option<f64>,
    /// AOA_SSA as ArduPlane computes it (its estimated velocity less its wind estimate: no
    /// gusts), not the true angles vanes would measure.
    #[arg(long, requires = "attitude_hz")]
    pub aoa_ssa_estimated: bool,
    /// Largest scheduling delay of a message, ms (default 4).
    #[arg(long, requires = "attitude_hz")]
    pub jitter_ms: Option<f64>,
    /// Age of the state each message carries, ms (default 0).
    #[arg(long, requires = "attitude_hz")]
    pub latency_ms: Option<f64>,
}

#[derive(clap::Args)]
pub struct ReplayArgs {
    /// The recording: a MAVLink .tlog, or a .csv from `sim --out`.
    pub file: PathBuf,
    /// Where to send: udpout:HOST:PORT.
    #[arg(long)]
    pub to: String,
    /// Speed factor (1.0: real time).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Start again from the beginning at the end, until interrupted.
    #[arg(long = "loop")]
    pub repeat: bool,
    /// System id a .csv flight is sent as.
    #[arg(long, default_value_t = 1)]
    pub system_id: u8,
    #[command(flatten)]
    pub rates: RatesArgs,
}

#[derive(clap::Args)]
pub struct ScoreArgs {
    /// The recording: a MAVLink .tlog, or a .csv from `sim --out`.
    pub file: PathBuf,
    /// The daemon's configuration (its ingest limits, system id, scorer age and model).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model file (overrides the configuration's).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Print the whole report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Alert with this rule, PROBABILITY:STEPS[,CLASS=PROBABILITY:STEPS...] (a class held
    /// to its own), instead of the model's (each model's that is not gated: a gated model's
    /// members keep their own).
    #[arg(long)]
    pub rule: Option<String>,
    #[command(flatten)]
    pub rates: RatesArgs,
}

#[cfg(feature = "train")]
#[derive(clap::Args)]
pub struct ExportArgs {
    /// Directory to write X_train.npy, y_train.npy, X_test.npy, y_test.npy and meta.json into.
    #[arg(long)]
    pub out: PathBuf,
    /// Master seed (1: the shipped model's training windows).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Training flights per class.
    #[arg(long, default_value_t = 100)]
    pub flights_per_class: usize,
}

#[cfg(feature = "sim")]
#[derive(clap::Args)]
pub struct SoakArgs {
    /// The flights: `paper` (the open-loop turn, 15-25 s, nominal hours in still air) or
    /// `closed-loop` (each flight's autopilot flies its own seeded mission, 30-120 s, received as
    /// a companion computer receives it; nominal hours in the soak's turbulence and noise).
    #[arg(long, value_enum, default_value_t = Scenario::Paper)]
    pub scenario: Scenario,
    /// Closed loop: the rate of ATTITUDE and every other message, Hz (default: the model's
    /// grid rate).
    #[arg(long)]
    pub attitude_hz: Option<f64>,
    /// Closed loop: AOA_SSA's rate, Hz (default: --attitude-hz); 0: not sent, so that the
    /// daemon derives alpha and sideslip from ground velocity, attitude and wind, as it must
    /// from a stream whose AOA_SSA is not measured.
    #[arg(long)]
    pub air_data_hz: Option<f64>,
    /// Closed loop: whose message set the stream is: ardupilot, or px4 (no AOA_SSA).
    #[arg(long)]
    pub autopilot: Option<damage_monitor::replay::Autopilot>,
    /// Wall-clock seconds of live flights.
    #[arg(long, default_value_t = 600.0)]
    pub duration_s: f64,
    /// Where to write the JSON report.
    #[arg(long)]
    pub report: PathBuf,
    /// Master seed of the flights.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Model file (default: the daemon's embedded models, of which it chooses by the stream:
    /// the anytime model for the paper's flights, the flight model for closed-loop missions).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub realism: RealismArgs,
    /// Do not burn a core meanwhile.
    #[arg(long)]
    pub no_burn: bool,
    /// Hours of nominal flight scored afterwards on the telemetry clock.
    #[arg(long, default_value_t = 10.0)]
    pub nominal_hours: f64,
    /// Alert with this rule, PROBABILITY:STEPS[,CLASS=PROBABILITY:STEPS...] (a class held
    /// to its own), instead of the model's (each model's that is not gated: a gated model's
    /// members keep their own).
    #[arg(long)]
    pub rule: Option<String>,
}

#[cfg(feature = "sim")]
#[derive(clap::Args)]
pub struct SimArgs {
    /// The flight: `paper` (the open-loop 45-degree turn) or `closed-loop` (the autopilot
    /// flies a seeded mission of turns both ways, climbs, descents and speed changes).
    #[arg(long, value_enum, default_value_t = Scenario::Paper)]
    pub scenario: Scenario,
    /// Damage class: nominal, wing, elevator, stabilizer, rudder or tail.
    #[arg(long, default_value = "nominal")]
    pub damage: DamageCase,
    /// Seed of the design point (and, closed loop, of the mission and the onset; the same seed
    /// gives the same design point for every class).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Damage onset, seconds from the start (default: paper 5 s; closed loop, a seeded time
    /// between 20 % and 90 % of the flight).
    #[arg(long, allow_negative_numbers = true)]
    pub onset_s: Option<f64>,
    /// Flight length, seconds (default: paper 8 s, closed loop 60 s).
    #[arg(long, allow_negative_numbers = true)]
    pub duration_s: Option<f64>,
    /// Output sample rate, Hz (must divide 200).
    #[arg(long, default_value_t = 200.0)]
    pub rate_hz: f64,
    #[command(flatten)]
    pub realism: RealismArgs,
    /// Where to write the flight CSV.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Draw the nominal and the five damaged trajectories from this design point (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write the flight as an autopilot would send it, as a MAVLink .tlog (HEARTBEAT at 1 Hz,
    /// the four telemetry messages at the chosen rates).
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// Stream the flight live to udpout:HOST:PORT as an autopilot would send it.
    #[arg(long)]
    pub to: Option<String>,
    /// Speed of the live stream (1.0: real time).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    #[command(flatten)]
    pub rates: RatesArgs,
    /// Send the --tlog / --to stream as a companion computer receives it: each message
    /// delayed by up to this many ms after its nominal time, at a seeded random phase (a 200 Hz
    /// flight; rates default to 200 Hz).
    #[arg(long)]
    pub jitter_ms: Option<f64>,
    /// With the companion stream: the age of the state each message carries, ms.
    #[arg(long)]
    pub latency_ms: Option<f64>,
    /// Send the --tlog / --to stream with this autopilot's messages, as a companion computer
    /// receives them (a 200 Hz flight): ardupilot (ATTITUDE, GLOBAL_POSITION_INT, VFR_HUD,
    /// AOA_SSA unless --air-data-hz 0, WIND) or px4 (ATTITUDE_QUATERNION, GLOBAL_POSITION_INT,
    /// LOCAL_POSITION_NED, VFR_HUD, ALTITUDE, WIND_COV).
    #[arg(long)]
    pub autopilot: Option<damage_monitor::replay::Autopilot>,
    /// With the companion stream: WIND (PX4: WIND_COV) rate, Hz (default 2).
    #[arg(long)]
    pub wind_hz: Option<f64>,
    /// Send AOA_SSA as ArduPlane computes it (its estimated velocity less its wind estimate:
    /// no gusts), not the true angles vanes would measure (a companion stream).
    #[arg(long)]
    pub aoa_ssa_estimated: bool,
}

#[cfg(feature = "sim")]
#[derive(clap::Args)]
pub struct DemoArgs {
    /// Seed of the design point.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Speed of the streamed flights (1.0: real time, about 50 s for the six flights).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
}

#[cfg(feature = "sim")]
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Model file (default: the embedded anytime model, which `serve` runs for a stream without
    /// the autopilot's commands).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Ticks of the scorer alone.
    #[arg(long, default_value_t = 20_000)]
    pub ticks: usize,
    /// Seconds of live ingest through the daemon (0: skip).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Pin the daemon's scorer thread to this CPU (`scorer.cpu`) in the live part.
    #[arg(long)]
    pub scorer_cpu: Option<usize>,
    /// Run the daemon's scorer thread under SCHED_FIFO at this priority
    /// (`scorer.realtime_priority`) in the live part.
    #[arg(long)]
    pub realtime_priority: Option<u8>,
    /// `scorer.prewarm_us` in the live part (default: the config's default).
    #[arg(long)]
    pub prewarm_us: Option<f64>,
    /// Seconds of spinning on the clock at the end, counting how often the CPU was taken away
    /// (interrupts, the kernel, a virtual machine's host), to judge the computer (0: skip).
    #[arg(long, default_value_t = 5.0)]
    pub gap_seconds: f64,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct ServeArgs {
    /// The TOML configuration (see systemd/damage-monitor.toml); absent: the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// What drives the ticks (overrides `scorer.clock`): wall (flight) or telemetry (replays
    /// faster than real time).
    #[arg(long)]
    pub clock: Option<ClockArg>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum ClockArg {
    Wall,
    Telemetry,
}

#[cfg(feature = "train")]
#[derive(clap::Args)]
pub struct TrainArgs {
    /// Where to write the model file.
    #[arg(long)]
    pub out: PathBuf,
    /// Master seed (the training, validation and test sets and the forest derive theirs from it).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Training flights per class (validation: half as many; test: as many).
    #[arg(long, default_value_t = 100)]
    pub flights_per_class: usize,
    /// Telemetry rate to train for, Hz (must divide 200).
    #[arg(long, default_value_t = 200.0)]
    pub rate_hz: f64,
    /// Feature transform: invariant (shipped) or paper (raw channels).
    #[arg(long, default_value = "invariant")]
    pub features: damage_monitor::features::FeatureKind,
    /// Channels the model reads: kinematic (the paper's 13) or with-commands (and the
    /// autopilot's aileron, elevator, rudder and throttle commands, from SERVO_OUTPUT_RAW).
    #[arg(long, default_value = "kinematic")]
    pub channels: damage_monitor::features::ChannelSet,
    /// Label every window of a damaged flight as damaged, as the paper does (default: only
    /// windows holding post-onset samples).
    #[arg(long)]
    pub paper_labels: bool,
    /// Trees.
    #[arg(long, default_value_t = 200)]
    pub trees: usize,
    /// Do not split a node of at most this many bootstrap samples (1: grow every tree until
    /// its leaves are pure, as the paper; larger: a smaller forest, smoother probabilities)
    #[arg(long, default_value_t = 1)]
    pub min_node_size: usize,
    /// Train on the paper's 0.5 s window grid only (default: also windows 0.1-0.4 s after onset).
    #[arg(long)]
    pub paper_windows: bool,
    /// Extra training windows this long after each onset, s, comma-separated (default
    /// 0.1,0.2,0.3,0.4; --paper-windows: none).
    #[arg(long, value_delimiter = ',', conflicts_with = "paper_windows")]
    pub early_windows_s: Option<Vec<f64>>,
    /// How long after each onset the training windows spaced --window-step-s go, s.
    #[arg(long, default_value_t = 3.0)]
    pub post_onset_s: f64,
    /// Spacing of the training windows after each onset, s (the paper: 0.5).
    #[arg(long, default_value_t = 0.5)]
    pub window_step_s: f64,
    /// Damage at a random time in A:B seconds in the training, validation and test flights
    /// (default: 5 s, the paper's protocol), with --train-duration-s.
    #[arg(long)]
    pub train_onset_range_s: Option<String>,
    /// Length of the training, validation and test flights, s.
    #[arg(long, default_value_t = 8.0)]
    pub train_duration_s: f64,
    /// `paper` (the open-loop turn) or `closed-loop` (each flight's autopilot flies its own
    /// seeded mission) for the training, validation and test flights.
    #[arg(long, value_enum, default_value_t = Scenario::Paper)]
    pub scenario: Scenario,
    #[command(flatten)]
    pub realism: RealismArgs,
    #[command(flatten)]
    pub set: SetRealismArgs,
    /// Length of the recent-change feature block, s (0: none, as the paper).
    #[arg(long, default_value_t = 0.5)]
    pub recent_s: f64,
    /// Weight of the recent-change block.
    #[arg(long, default_value_t = 3.0)]
    pub recent_weight: f32,
    /// What the recent block's changes are measured from: first (its first sample) or mean
    /// (the mean of the window before it, steadier under gusts and noise).
    #[arg(long, default_value = "first")]
    pub recent_reference: damage_monitor::features::RecentReference,
    /// Lags of the short-change block (0: none): the newest sample's change since each of
    /// this many earlier samples, --short-step-s apart (within --recent-s), which gusts move
    /// little over a tenth of a second; these reach the forest directly too.
    #[arg(long, default_value_t = 0)]
    pub short_lags: usize,
    /// Time between the short block's lags, s.
    #[arg(long, default_value_t = 0.1)]
    pub short_step_s: f64,
    /// Weight of the short-change block.
    #[arg(long, default_value_t = 3.0)]
    pub short_weight: f32,
    /// Weight of the response block (0: none): each surface's effectiveness and each axis's
    /// damping fitted over the recent block; needs --channels with-commands.
    #[arg(long, default_value_t = 0.0)]
    pub response_weight: f32,
    /// Fit the response block over the last this many seconds instead of the recent block
    /// (its surfaces' effectiveness needs one to four seconds of gusts; `survey --responses`).
    #[arg(long)]
    pub response_s: Option<f64>,
    /// Fit each axis's response with its airflow angle too (sideslip for roll and yaw, angle
    /// of attack for pitch), so that a gust's own moment is not read as the surface's
    /// effectiveness; needs --response-weight.
    #[arg(long)]
    pub response_airflow: bool,
    /// Spacing of the samples kept in the 5 s window, s (0: every sample, as the paper).
    #[arg(long, default_value_t = 0.02)]
    pub long_period_s: f64,
    /// Spacing of the nominal training windows before the onset, counted back from it, s.
    #[arg(long, default_value_t = 5.0)]
    pub pre_onset_step_s: f64,
    /// Scoring rate the model is trained and evaluated for, Hz (the daemon ticks at the
    /// model's rate; 20: the paper's).
    #[arg(long, default_value_t = 20.0)]
    pub tick_hz: f64,
    /// Use this alert rule, PROBABILITY:STEPS[,CLASS=PROBABILITY:STEPS...] (e.g. the
    /// paper's 0.575:2), instead of the one the validation search picks.
    #[arg(long)]
    pub rule: Option<String>,
    /// Search the rule within a false-alarm budget on this many hours of nominal flight
    /// (120 s flights of the sets' realism, a seed of their own): the most accurate rule on the
    /// validation flights among those with at most --rule-false-alarms there. 0: validation
    /// flights only (the paper's search).
    #[arg(long, default_value_t = 0.0)]
    pub rule_nominal_hours: f64,
    /// False alarms the rule may give on the --rule-nominal-hours.
    #[arg(long, default_value_t = 0)]
    pub rule_false_alarms: usize,
    /// With --rule-nominal-hours, search each damage class's own threshold and persistence
    /// too (the model file is then format version 7).
    #[arg(long)]
    pub rule_per_class: bool,
    /// With --rule-nominal-hours, search sums beside the streaks: a class fires when its
    /// probability less a drift, summed tick by tick and floored at zero, reaches a limit
    /// (Page's CUSUM; drift 0.20-0.70, limit 0.1-6; the model file is then format version 12).
    #[arg(long)]
    pub rule_sums: bool,
    /// With --rule-sums, the lowest drift the sums may have (0.20-0.70; default 0.20): a tick
    /// adds to a class's sum only when its probability is above the drift, so a floor of 0.5
    /// counts only ticks at which the class holds most of the forest's votes.
    #[arg(long, default_value_t = 0.2)]
    pub rule_sum_drift_from: f32,
    /// With --rule-nominal-hours, fly this share of those nominal flights in still air (the
    /// rest in the sets' W20), e.g. 0.5.
    #[arg(long, default_value_t = 0.0)]
    pub rule_nominal_still_share: f64,
    /// With --rule-nominal-hours, fly this share of those nominal flights at the top of the
    /// sets' W20 range (its roughest air, e.g. 30 kt of --mix-w20-kt 8:30; the rest over the
    /// range), e.g. 0.5.
    #[arg(long, default_value_t = 0.0)]
    pub rule_nominal_top_share: f64,
    /// With --rule-nominal-hours, the margin the rule keeps to its budget: a number (0-0.5),
    /// the rule with every class's threshold or drift that much lower must keep within the
    /// budget too; or `held-out`, the smallest margin (0-0.2 by 0.025) whose rule, searched on
    /// half the nominal flights, keeps within the budget on the other half, both ways round.
    #[arg(long, default_value = "0")]
    pub rule_margin: String,
    /// The lowest probability threshold the rule search tries, in 0.025 steps up to 0.900
    /// (the paper's grid starts at 0.400; below it a class may fire without leading).
    #[arg(long, default_value_t = 0.4)]
    pub rule_grid_from: f32,
    /// Precision of the stored PCA basis: f32, or f16 (rounded before the forest is grown; the
    /// tick then streams half the bytes, with the same scores on every CPU).
    #[arg(long, default_value = "f32", value_parser = ["f32", "f16"])]
    pub basis_precision: String,
    /// PCA route: `exact` (Gram matrix, n x n memory), `randomized` (Halko-Martinsson-Tropp,
    /// streaming), or `auto` (exact up to 12000 windows).
    #[arg(long, default_value = "auto", value_parser = ["auto", "exact", "randomized"])]
    pub pca: String,
    /// Components kept: the fewest explaining this share of the windows' variance (CPVE; the
    /// paper: 0.99).
    #[arg(long, default_value_t = 0.99)]
    pub cpve: f64,
    /// Test flights per class scored after training (default: --flights-per-class).
    #[arg(long)]
    pub test_flights_per_class: Option<usize>,
    /// Validation flights per class, scored tick by tick for the rule's search (default: half
    /// of --flights-per-class, rounded up, at most 250): at scale the longest stage.
    #[arg(long)]
    pub validation_flights_per_class: Option<usize>,
    /// Fit an out-of-envelope test (PCA residual and Hotelling's T^2 limits) that reports
    /// OUT_OF_ENVELOPE after this many windows in a row beyond a limit; 0: none (default: 10
    /// for --scenario closed-loop, 0 for the paper's protocol).
    #[arg(long)]
    pub envelope_ticks: Option<u32>,
    /// Quantile of the validation flights' undamaged windows each envelope limit is set at.
    #[arg(long, default_value_t = 0.999)]
    pub envelope_quantile: f64,
    /// Factor on that quantile.
    #[arg(long, default_value_t = 1.2)]
    pub envelope_margin: f64,
    /// Write the training figures (CPVE, OOB error) and the test evaluation here.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

#[cfg(feature = "train")]
#[derive(clap::Args)]
pub struct EvaluateArgs {
    /// The model file.
    #[arg(long)]
    pub model: PathBuf,
    #[command(flatten)]
    pub test: TestSetArgs,
    /// Score with this alert rule, PROBABILITY:STEPS[,CLASS=PROBABILITY:STEPS...] (a class
    /// held to its own), instead of the model's; again for each further rule to compare on
    /// the same traces (one line each; the report is the first's). Not for a gated model,
    /// whose members each keep their own.
    #[arg(long)]
    pub rule: Vec<String>,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
}

/// Join a calm-air model and a rough-air model into one gated model, evaluate it on a test set
/// and write it with its card.
#[cfg(feature = "train")]
#[derive(clap::Args)]
pub struct GateArgs {
    /// The calm-air member (its card's fields are the gated model's).
    #[arg(long)]
    pub calm: PathBuf,
    /// The rough-air member: the same grid, window, tick, channels and classes.
    #[arg(long)]
    pub rough: PathBuf,
    /// The command channel whose activity (the RMS of its sample-to-sample change over the
    /// window) chooses the member.
    #[arg(long, default_value = "elevator_cmd_pct")]
    pub gate_channel: String,
    /// The rough-air member takes over above this activity, the channel's unit per sample.
    #[arg(long)]
    pub rise: f32,
    /// And hands back below this one (default: the same as --rise).
    #[arg(long)]
    pub fall: Option<f32>,
    /// Fit an implied-weight test into the envelope: lift's coefficient on the nominal flights
    /// of the test set's air and design drawn with this seed, its range on those of the next
    /// seed (default: none).
    #[arg(long)]
    pub weight_check_seed: Option<u64>,
    /// Widen each member's SPE and T^2 limits to cover the windows it scores on nominal flights
    /// of the test set's design and air drawn with this seed and the next (a drawn W20 range
    /// flown in three strata, seeds from this one on), as long as the soak's (120 s) or the
    /// test set's if longer: training's quantile and margin, in the stratum that needs them
    /// widest (default: the members' own limits).
    #[arg(long)]
    pub envelope_seed: Option<u64>,
    #[command(flatten)]
    pub test: TestSetArgs,
    /// The gated model file (its card, .json, beside it).
    #[arg(long)]
    pub out: PathBuf,
}

/// The test flights of `evaluate` and `gate`.
#[cfg(feature = "train")]
#[derive(clap::Args)]
pub struct TestSetArgs {
    /// The test flights: `paper` (the open-loop turn) or `closed-loop` (each flight's
    /// autopilot flies its own seeded mission).
    #[arg(long, value_enum, default_value_t = Scenario::Paper)]
    pub scenario: Scenario,
    /// Seed of the test set's design (the model card's `test_seed` reproduces its metrics).
    #[arg(long)]
    pub seed: u64,
    /// Flights per class.
    #[arg(long, default_value_t = 100)]
    pub flights_per_class: usize,
    /// Damage onset, s.
    #[arg(long, conflicts_with = "onset_range_s")]
    pub onset_s: Option<f64>,
    /// Damage at a random time in A:B seconds, e.g. 5:20 (with a longer --duration-s).
    #[arg(long)]
    pub onset_range_s: Option<String>,
    /// Flight length, s.
    #[arg(long, default_value_t = 8.0)]
    pub duration_s: f64,
    /// Search each damaged flight's alert up to this long after the onset, s (the paper's 2 s;
    /// an alert after it is a miss).
    #[arg(long, default_value_t = 2.0)]
    pub horizon_s: f64,
    #[command(flatten)]
    pub realism: RealismArgs,
    #[command(flatten)]
    pub set: SetRealismArgs,
    /// Every flight at this gross weight, lb (the design's range is 39-65), its moments of
    /// inertia scaled with it: an aircraft outside the training envelope.
    #[arg(long)]
    pub weight_lb: Option<f64>,
}

#[cfg(feature = "sim")]
#[derive(clap::Args)]
pub struct SurveyArgs {
    /// `paper` (the open-loop turn) or `closed-loop` (the autopilot's step mission: its holds,
    /// and what each damage does under it).
    #[arg(long, value_enum, default_value_t = Scenario::Paper)]
    pub scenario: Scenario,
    /// Number of design points (default: paper 600, closed loop 30).
    #[arg(long)]
    pub points: Option<usize>,
    /// Seed of the Latin hypercube.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// With `closed-loop`: each damage's kinematic signature under the autopilot against what
    /// turbulence and sensor noise do to the same channels in the same time (default 20 points).
    #[arg(long)]
    pub signatures: bool,
    /// With `closed-loop`: how far angle of attack and sideslip derived from ground velocity,
    /// attitude and wind (what the daemon uses without AOA_SSA) fall from the true ones, in
    /// still air and the standard's light and moderate turbulence, with the wind estimate and
    /// without (default 20 points of 60 s).
    #[arg(long, conflicts_with = "signatures")]
    pub air_data: bool,
    /// With `closed-loop`: how soon each surface's fitted effectiveness (the response block's
    /// `a`) leaves its nominal range after each damage, over fits of 0.5-4 s, in sensor noise
    /// and the standard's light and moderate turbulence (default 20 points).
    #[arg(long, conflicts_with_all = ["signatures", "air_data"])]
    pub responses: bool,
    /// With --responses: fit each axis with its airflow angle too (`train
    /// --response-airflow`).
    #[arg(long, requires = "responses")]
    pub response_airflow: bool,
    /// With --response-airflow: the angles derived from ground velocity, attitude and the
    /// steady wind (as the daemon derives them without AOA_SSA, and ArduPlane its own AOA_SSA),
    /// not the true ones that vanes would measure, gusts and all.
    #[arg(long, requires = "response_airflow")]
    pub derived_air_data: bool,
    /// With --response-airflow: in place of the angles, the accelerometer's lateral and upward
    /// specific force (the side force and lift the airflow makes, gusts and all), with this
    /// much white noise on each 50 Hz sample, m/s^2 (1 sigma).
    #[arg(
        long,
        requires = "response_airflow",
        conflicts_with = "derived_air_data",
        value_name = "NOISE_MPS2"
    )]
    pub accelerometer: Option<f64>,
    /// With --accelerometer: pass the noisy force through a first-order low-pass at this
    /// corner, Hz (0: none).
    #[arg(long, requires = "accelerometer", default_value_t = 0.0)]
    pub accelerometer_lowpass_hz: f64,
}

/// Which flight `sim` and `survey` fly.
#[cfg(feature = "sim")]
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Scenario {
    /// The paper's open-loop 45-degree turn.
    Paper,
    /// The autopilot flying a seeded mission.
    ClosedLoop,
}

#[cfg(feature = "sim")]
impl SimArgs {
    /// The flight this command line asks for, of class `damage`.
    ///
    /// # Errors
    /// [`SimError`] if the design point does not trim (closed loop: its mission's speed floor).
    pub fn spec(&self, damage: DamageCase) -> Result<FlightSpec, SimError> {
        let mut spec = match self.scenario {
            Scenario::Paper => {
                let mut spec = FlightSpec::paper(DesignPoint::from_seed(self.seed), damage);
                spec.duration_s = self.duration_s.unwrap_or(8.0);
                spec.onset_s = self.onset_s.unwrap_or(5.0);
                spec
            }
            Scenario::ClosedLoop => {
                let duration = self.duration_s.unwrap_or(60.0);
                let onset = self.onset_s.unwrap_or_else(|| {
                    let u = (self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 11) as f64
                        / (1u64 << 53) as f64;
                    (duration * (0.2 + 0.7 * u) / DT).round() * DT
                });
                FlightSpec::closed_loop(self.seed, damage, duration, onset)?
            }
        };
        spec.rate_hz = self.rate_hz;
        spec.turbulence = self.realism.turbulence;
        (spec.sensor_noise, spec.noise_scale) = self.realism.noise();
        spec.noise_seed = self.seed;
        Ok(spec)
    }
}

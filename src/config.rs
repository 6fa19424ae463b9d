//! The daemon's configuration: TOML, one struct per stage, unknown keys refused, units in the
//! key names, defaults that work out of the box (the embedded model, MAVLink on
//! `udpin:127.0.0.1:14550`). [`Config::problems`] lists every problem at once (`validate`).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::ingest::{AirDataMode, Pipeline};
use crate::link::Endpoint;
use crate::telemetry::ServoOutput;

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The model.
    pub model: ModelConfig,
    /// Telemetry input.
    pub ingest: IngestConfig,
    /// The 20 Hz scorer.
    pub scorer: ScorerConfig,
    /// Pilot alerts.
    pub alerts: AlertConfig,
    /// Recording what is ingested.
    pub record: RecordConfig,
}

/// Recording the ingested MAVLink frames to a .tlog.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// The .tlog to append to; absent: no recording.
    pub path: Option<PathBuf>,
    /// Rotate the file when it would grow past this many bytes.
    pub rotate_bytes: u64,
    /// Rotated files kept (`path.1` newest ... `path.N`); older ones are deleted.
    pub keep_files: usize,
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            path: None,
            rotate_bytes: 64 << 20,
            keep_files: 8,
        }
    }
}

/// What drives the scorer's ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// An absolute schedule on the monotonic wall clock (flight).
    #[default]
    Wall,
    /// Telemetry time: a tick whenever telemetry time passes the next tick time, so a
    /// recording replayed faster than real time gets the decisions real time would give.
    /// Ingest then waits for the scorer instead of dropping samples.
    Telemetry,
}

/// Which model to load.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Model file; empty or absent: the three models embedded in the binary
    /// ([`crate::model::load_set`]): `models/gtm-flight.bin` (closed loop under an autopilot,
    /// with its commands; gated between a calm-air and a rough-air member), then
    /// `models/gtm-bank45-anytime.bin` (the paper's open-loop turn, damage at any time), then
    /// `models/gtm-flight-10hz.bin` (the flight model's recipe at a telemetry radio's 10 Hz).
    pub path: Option<PathBuf>,
    /// Further model files, in order of preference after `path` (or the embedded three): the
    /// daemon scores with the first the stream fits ([`crate::ingest::Pipeline::stream_fits`]:
    /// its ATTITUDE rate within `ingest.max_interpolated_periods` and, for a model that reads
    /// the commands, SERVO_OUTPUT_RAW at that rate and the autopilot flying), and changes when
    /// the stream does.
    pub alternatives: Vec<PathBuf>,
}

/// The longest `ingest.max_gap_s` allowed, s.
pub const MAX_GAP_LIMIT_S: f64 = 10.0;

/// Telemetry input.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// The telemetry link: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT`,
    /// `tcpin:HOST:PORT` or `serial:DEVICE:BAUD`. MAVLink 1/2 and (on UDP) the simulator's
    /// native frames are accepted (told apart by their first bytes).
    pub listen: String,
    /// MAVLink system id of the autopilot; frames from other systems are counted and dropped.
    pub autopilot_system_id: u8,
    /// Samples the ingest-to-scorer queue holds; when full the newest sample is dropped and
    /// counted.
    pub queue_capacity: usize,
    /// A message group (position, airspeed, air data) older than this makes samples stale, s.
    pub stale_s: f64,
    /// A longer silence between samples restarts the window, s (at most
    /// [`MAX_GAP_LIMIT_S`]: the resampler interpolates across anything shorter).
    pub max_gap_s: f64,
    /// Ask the autopilot (MAV_CMD_SET_MESSAGE_INTERVAL) to send ATTITUDE, GLOBAL_POSITION_INT,
    /// VFR_HUD and AOA_SSA at this rate, and its wind estimate (WIND, WIND_COV) at 2 Hz, Hz;
    /// 0: do not ask.
    pub request_message_rate_hz: f64,
    /// Samples are refused (DEGRADED, the rate needed named) while ATTITUDE arrives more than
    /// this many of the model's grid periods apart (median interval): the 200 Hz models need
    /// ATTITUDE at 50 Hz or more. 1 to 1000; for a model that reads the commands at most 2,
    /// and at most 0.1 s or one grid period
    /// ([`crate::ingest::commands_max_interpolated_periods`]: 1 at 10 Hz).
    pub max_interpolated_periods: f64,
    /// Which autopilot output carries each command a model may read (SERVO_OUTPUT_RAW), and
    /// its pulse widths: ArduPlane's defaults unless set.
    pub commands: CommandOutputs,
    /// Where angle of attack and sideslip come from: `"aoa_ssa"` (the AOA_SSA message),
    /// `"derived"` (ground velocity less the autopilot's wind estimate, in body axes: for
    /// PX4 and streams without AOA_SSA) or `"auto"` (AOA_SSA if it arrives, derived otherwise;
    /// the reports say which).
    pub air_data: AirDataMode,
    /// MAVLink 2 signing with the 32-byte key in this file (64 hex digits: the SHA-256 of the
    /// passphrase MAVProxy's `signing setup` takes; the file must not be readable by group or
    /// others): frames that are not signed with it are refused, and every frame the daemon
    /// sends is signed with it. Absent: no signing.
    pub signing_key_file: Option<PathBuf>,
}

impl Default for IngestConfig {
    fn default() -> Self {
        IngestConfig {
            listen: "udpin:127.0.0.1:14550".into(),
            autopilot_system_id: 1,
            queue_capacity: 4096,
            stale_s: 0.5,
            max_gap_s: 0.25,
            request_message_rate_hz: 0.0,
            air_data: AirDataMode::Auto,
            max_interpolated_periods: crate::ingest::MAX_INTERPOLATED_PERIODS,
            commands: CommandOutputs::default(),
            signing_key_file: None,
        }
    }
}

/// `[ingest.commands]`: the autopilot output of each command channel, as ArduPilot's
/// `SERVOn_FUNCTION`, `SERVOn_MIN`, `SERVOn_TRIM`, `SERVOn_MAX` and `SERVOn_REVERSED` set it
/// (each key a table `{ output, min_us, trim_us, max_us, reversed }`). Read only by a model
/// that reads the commands.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommandOutputs {
    /// Aileron (ArduPlane default: output 1, 1100/1500/1900 us).
    pub aileron: ServoOutput,
    /// Elevator (output 2).
    pub elevator: ServoOutput,
    /// Rudder (output 4).
    pub rudder: ServoOutput,
    /// Throttle (output 3, trimmed at its minimum, 1100 us).
    pub throttle: ServoOutput,
}

impl Default for CommandOutputs {
    fn default() -> Self {
        let [aileron, elevator, rudder, throttle] = ServoOutput::ARDUPLANE;
        CommandOutputs {
            aileron,
            elevator,
            rudder,
            throttle,
        }
    }
}

impl CommandOutputs {
    /// In [`crate::telemetry::Channel::COMMANDS`] order.
    pub fn outputs(&self) -> [ServoOutput; crate::telemetry::N_COMMANDS] {
        [self.aileron, self.elevator, self.rudder, self.throttle]
    }

    fn problems(&self, out: &mut Vec<String>) {
        let names = ["aileron", "elevator", "rudder", "throttle"];
        let outputs = self.outputs();
        for (name, o) in names.iter().zip(&outputs) {
            if let Some(p) = o.problem() {
                out.push(format!("ingest.commands.{name}: {p}"));
            }
        }
        for i in 0..outputs.len() {
            for j in i + 1..outputs.len() {
                if outputs[i].output == outputs[j].output {
                    out.push(format!(
                        "ingest.commands: {} and {} are both on output {}",
                        names[i], names[j], outputs[i].output
                    ));
                }
            }
        }
    }
}

/// The scorer.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScorerConfig {
    /// The newest sample may be at most this old when a tick scores, s; older: DEGRADED.
    pub max_age_s: f64,
    /// Log a summary line this often, s.
    pub summary_interval_s: f64,
    /// `wall` (flight) or `telemetry` (replays faster than real time).
    pub clock: Clock,
    /// Pin the scorer thread to this CPU and keep the daemon's other threads off it, so the
    /// basis and the forest stay in that core's cache between ticks (Linux; absent: no pinning).
    pub cpu: Option<usize>,
    /// This long before each wall-clock tick, re-score the last window again and again
    /// (deciding nothing) until the tick is due, so the tick itself finds the basis, the forest
    /// and the core's predictors warm, us; 0: off. Costs this much CPU per tick (2 % of a
    /// core at 1000 us and 20 Hz; `damage-monitor bench --prewarm-us` measures the trade).
    pub prewarm_us: f64,
    /// Run the scorer thread under SCHED_FIFO at this priority (1..=99), so ingest and the
    /// alert sender cannot preempt a tick mid-computation (Linux; needs CAP_SYS_NICE or a
    /// RLIMIT_RTPRIO at least this high, which the shipped unit grants; absent: normal
    /// scheduling). If the kernel refuses, the daemon logs a WARN and runs unprioritised.
    pub realtime_priority: Option<u8>,
}

impl Default for ScorerConfig {
    fn default() -> Self {
        ScorerConfig {
            max_age_s: 0.5,
            summary_interval_s: 60.0,
            clock: Clock::Wall,
            cpu: None,
            prewarm_us: 1000.0,
            realtime_priority: None,
        }
    }
}

/// Pilot alerts.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlertConfig {
    /// JSON-lines alert log, appended and fsynced before an alert counts as sent.
    pub file: PathBuf,
    /// Repeat a latched damage alert this often, s.
    pub repeat_interval_s: f64,
    /// MAVLink system id the daemon sends as (usually the autopilot's own system).
    pub system_id: u8,
    /// Also send the class probabilities of every window scored (one per tick period) as
    /// NAMED_VALUE_FLOAT (`dm_nominal`, `dm_wing`, `dm_elev`, `dm_stab`, `dm_rudder`,
    /// `dm_tail`) for ground-station graphs.
    pub named_value_float: bool,
}

impl Default for AlertConfig {
    fn default() -> Self {
        AlertConfig {
            file: PathBuf::from("damage-monitor-alerts.jsonl"),
            repeat_interval_s: 5.0,
            system_id: 1,
            named_value_float: false,
        }
    }
}

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Not valid TOML for this configuration.
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// The signing key named by the configuration cannot be used.
    #[error(transparent)]
    SigningKey(#[from] SigningKeyError),
    /// Values out of range.
    #[error("config {path}: {}", problems.join("; "))]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Every problem found.
        problems: Vec<String>,
    },
}

/// Parse the telemetry link (`ingest.listen`).
pub fn parse_listen(s: &str) -> Result<Endpoint, String> {
    s.parse::<Endpoint>()
        .map_err(|e| format!("ingest.listen {e}"))
}

/// Why a signing key file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// The file cannot be read.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// Group or others can read it.
    #[error("readable by group or others (mode {0:o}); chmod 600 it")]
    Exposed(u32),
    /// Not 64 hex digits.
    #[error("expected 64 hex digits (a 32-byte key)")]
    NotHex,
}

/// Why a signing key could not be loaded: the file and the reason.
#[derive(Debug, thiserror::Error)]
#[error("ingest.signing_key_file {}: {source}", path.display())]
pub struct SigningKeyError {
    /// The key file.
    pub path: PathBuf,
    /// What is wrong with it.
    #[source]
    pub source: KeyError,
}

/// Read a MAVLink 2 signing key: 64 hex digits (surrounding whitespace ignored) in a file
/// that group and others cannot read.
///
/// # Errors
/// [`SigningKeyError`], naming the file and the problem.
pub fn load_signing_key(path: &Path) -> Result<[u8; 32], SigningKeyError> {
    let fail = |source: KeyError| SigningKeyError {
        path: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(|e| fail(e.into()))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode();
        if mode & 0o077 != 0 {
            return Err(fail(KeyError::Exposed(mode & 0o777)));
        }
    }
    #[cfg(not(unix))]
    let _ = meta;
    let text = std::fs::read_to_string(path).map_err(|e| fail(e.into()))?;
    let hex = text.trim();
    if hex.len() != 64 || !hex.is_ascii() {
        return Err(fail(KeyError::NotHex));
    }
    let mut key = [0u8; 32];
    for (k, b) in key.iter_mut().enumerate() {
        *b = u8::from_str_radix(&hex[2 * k..2 * k + 2], 16).map_err(|_| fail(KeyError::NotHex))?;
    }
    Ok(key)
}

impl Config {
    /// The ingest pipeline this configuration asks for, onto `model`'s grid: the autopilot's
    /// system id, the staleness and gap limits, the command outputs (required when the model
    /// reads the commands), and MAVLink 2 signing when `ingest.signing_key_file` is set. `serve` and `score` both build theirs here, so a
    /// recording is scored offline with the rules that apply live.
    ///
    /// # Errors
    /// [`SigningKeyError`] if the key file cannot be used.
    pub fn pipeline(&self, model: &crate::model::Model) -> Result<Pipeline, SigningKeyError> {
        let i = &self.ingest;
        let p = Pipeline::new(
            i.autopilot_system_id,
            model.sample_rate_hz,
            i.stale_s,
            i.max_gap_s,
        )
        .air_data(i.air_data)
        .max_interpolated_periods(if model.features.channels.commands() {
            i.max_interpolated_periods
                .min(crate::ingest::commands_max_interpolated_periods(
                    model.sample_rate_hz,
                ))
        } else {
            i.max_interpolated_periods
        })
        .commands(i.commands.outputs())
        .require_commands(model.features.channels.commands());
        Ok(match &i.signing_key_file {
            Some(k) => p.require_signing(load_signing_key(k)?),
            None => p,
        })
    }

    /// Parse a configuration from TOML text (`path` names it in errors).
    ///
    /// # Errors
    /// [`ConfigError::Parse`] for bad TOML or unknown keys, [`ConfigError::Invalid`] with every
    /// out-of-range value.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let c: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let problems = c.problems();
        if problems.is_empty() {
            Ok(c)
        } else {
            Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                problems,
            })
        }
    }

    /// Read and check a configuration file.
    ///
    /// # Errors
    /// As [`Config::from_toml_str`], or [`ConfigError::Io`].
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Config::from_toml_str(&text, path)
    }

    /// Every problem with the values (empty when usable).
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if let Err(e) = parse_listen(&self.ingest.listen) {
            p.push(e);
        }
        self.ingest.commands.problems(&mut p);
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if self.ingest.queue_capacity == 0 {
            p.push("ingest.queue_capacity must be at least 1".into());
        }
        for (k, v) in [
            ("ingest.stale_s", self.ingest.stale_s),
            ("ingest.max_gap_s", self.ingest.max_gap_s),
            ("scorer.max_age_s", self.scorer.max_age_s),
            ("scorer.summary_interval_s", self.scorer.summary_interval_s),
            ("alerts.repeat_interval_s", self.alerts.repeat_interval_s),
        ] {
            if !pos(v) {
                p.push(format!("{k} must be a positive number of seconds, got {v}"));
            }
        }
        if self.ingest.max_gap_s > MAX_GAP_LIMIT_S {
            p.push(format!(
                "ingest.max_gap_s must be at most {MAX_GAP_LIMIT_S} s (the resampler interpolates across any shorter silence), got {}",
                self.ingest.max_gap_s
            ));
        }
        let m = self.ingest.max_interpolated_periods;
        if !(m.is_finite() && (1.0..=1000.0).contains(&m)) {
            p.push(format!(
                "ingest.max_interpolated_periods must be 1 to 1000 grid periods, got {m}"
            ));
        }
        if self.alerts.file.as_os_str().is_empty() {
            p.push("alerts.file must name a file".into());
        }
        let r = self.ingest.request_message_rate_hz;
        if !(r.is_finite() && (0.0..=1000.0).contains(&r)) {
            p.push(format!(
                "ingest.request_message_rate_hz must be 0 (off) or a rate up to 1000 Hz, got {r}"
            ));
        }
        if let Some(k) = &self.ingest.signing_key_file
            && let Err(e) = load_signing_key(k)
        {
            p.push(e.to_string());
        }
        let w = self.scorer.prewarm_us;
        if !(w.is_finite() && (0.0..=25_000.0).contains(&w)) {
            p.push(format!(
                "scorer.prewarm_us must be 0 (off) to 25000, got {w}"
            ));
        }
        if let Some(r) = self.scorer.realtime_priority
            && !(1..=99).contains(&r)
        {
            p.push(format!(
                "scorer.realtime_priority must be 1 to 99 (SCHED_FIFO), got {r}"
            ));
        }
        if let Some(c) = self.scorer.cpu {
            let n = std::thread::available_parallelism().map_or(1, |n| n.get());
            if c >= n {
                p.push(format!(
                    "scorer.cpu {c}: this computer has CPUs 0..{}",
                    n - 1
                ));
            }
        }
        if let Some(path) = &self.record.path {
            if path.as_os_str().is_empty() {
                p.push("record.path must name a file (or be left out)".into());
            }
            if self.record.rotate_bytes < 4096 {
                p.push(format!(
                    "record.rotate_bytes must be at least 4096, got {}",
                    self.record.rotate_bytes
                ));
            }
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_work_and_the_example_config_parses() {
        let c = Config::from_toml_str("", Path::new("x.toml")).unwrap();
        assert_eq!(c, Config::default());
        let example = include_str!("../systemd/damage-monitor.toml");
        let c = Config::from_toml_str(example, Path::new("damage-monitor.toml")).unwrap();
        assert_eq!(c.ingest.listen, "udpin:127.0.0.1:14550");
        assert_eq!(c.scorer.realtime_priority, Some(10));
        assert_eq!(c.ingest.air_data, AirDataMode::Auto);
        assert_eq!(c.ingest.max_interpolated_periods, 4.0);
    }

    #[test]
    fn command_outputs_are_configured_and_checked() {
        let c = Config::from_toml_str(
            "[ingest.commands]\naileron = { output = 6, min_us = 1000, trim_us = 1520, max_us = 2000, reversed = true }\n",
            Path::new("a.toml"),
        )
        .unwrap();
        let o = c.ingest.commands.outputs();
        assert_eq!((o[0].output, o[0].trim_us, o[0].reversed), (6, 1520, true));
        assert_eq!(o[1..], ServoOutput::ARDUPLANE[1..]);
        for (toml, want) in [
            (
                "elevator = { output = 1, min_us = 1100, trim_us = 1500, max_us = 1900 }",
                "aileron and elevator are both on output 1",
            ),
            (
                "rudder = { output = 4, min_us = 1600, trim_us = 1500, max_us = 1900 }",
                "ingest.commands.rudder: output 4: min 1600 us, trim 1500 us",
            ),
            (
                "throttle = { output = 17, min_us = 1100, trim_us = 1100, max_us = 1900 }",
                "output 17 must be 1 to 16",
            ),
            ("flaps = { output = 5 }", "unknown field"),
        ] {
            let e =
                Config::from_toml_str(&format!("[ingest.commands]\n{toml}\n"), Path::new("a.toml"))
                    .unwrap_err()
                    .to_string();
            assert!(e.contains(want), "{toml}: {e}");
        }
    }

    #[test]
    fn the_air_data_source_and_the_rate_limit_are_configured_and_checked() {
        let c = Config::from_toml_str("[ingest]\nair_data = \"derived\"\n", Path::new("a.toml"))
            .unwrap();
        assert_eq!(c.ingest.air_data, AirDataMode::Derived);
        let e = Config::from_toml_str("[ingest]\nair_data = \"pitot\"\n", Path::new("a.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("pitot") && e.contains("aoa_ssa"), "{e}");
        let e = Config::from_toml_str(
            "[ingest]\nmax_interpolated_periods = 0.5\n",
            Path::new("a.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("ingest.max_interpolated_periods must be 1 to 1000"),
            "{e}"
        );
    }

    #[test]
    fn a_realtime_priority_outside_sched_fifo_is_refused() {
        for (v, ok) in [(0, false), (1, true), (99, true), (100, false)] {
            let r = Config::from_toml_str(
                &format!("[scorer]\nrealtime_priority = {v}\n"),
                Path::new("rt.toml"),
            );
            assert_eq!(r.is_ok(), ok, "{v}: {r:?}");
            if let Err(e) = r {
                assert!(e.to_string().contains("realtime_priority"), "{e}");
            }
        }
    }

    #[test]
    fn unknown_keys_and_bad_values_are_all_reported() {
        let e =
            Config::from_toml_str("[ingest]\nlisten_port = 5\n", Path::new("a.toml")).unwrap_err();
        assert!(e.to_string().contains("listen_port"), "{e}");
        let e = Config::from_toml_str(
            "[ingest]\nlisten = \"quic:1.2.3.4:5\"\nqueue_capacity = 0\nmax_gap_s = 1e6\n[scorer]\nmax_age_s = -1\n",
            Path::new("b.toml"),
        )
        .unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("b.toml")
                && s.contains("udpin")
                && s.contains("queue_capacity")
                && s.contains("max_gap_s must be at most 10")
                && s.contains("max_age_s"),
            "{s}"
        );
    }

    #[test]
    fn a_signing_key_must_be_private_and_64_hex_digits() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("dm-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let k = dir.join("key");
        std::fs::write(&k, format!("{}\n", "ab".repeat(32))).unwrap();
        std::fs::set_permissions(&k, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = load_signing_key(&k).unwrap_err().to_string();
        assert!(
            e.contains("readable by group or others") && e.contains("644"),
            "{e}"
        );
        std::fs::set_permissions(&k, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(load_signing_key(&k).unwrap(), [0xab; 32]);
        std::fs::write(&k, "abcd").unwrap();
        let e = load_signing_key(&k).unwrap_err();
        assert!(matches!(e.source, KeyError::NotHex), "{e}");
        assert!(e.to_string().contains("64 hex digits"), "{e}");
        let mut c = Config::default();
        c.ingest.signing_key_file = Some(dir.join("missing"));
        assert!(c.problems().iter().any(|p| p.contains("missing")));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! The daemon's configuration: TOML, one struct per stage, unknown keys refused, units in the
//! key names, defaults that work out of the box (the embedded model, MAVLink on
//! `udpin:127.0.0.1:14550`). [`Config::problems`] lists every problem at once (`validate`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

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
}

/// Which model to load.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Model file; empty or absent: the model embedded in the binary (`models/gtm-bank45.bin`).
    pub path: Option<PathBuf>,
}

/// Telemetry input.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Where to listen: `udpin:HOST:PORT`. MAVLink 1/2 and the simulator's native frames are
    /// both accepted on it (told apart by their first byte).
    pub listen: String,
    /// MAVLink system id of the autopilot; frames from other systems are counted and dropped.
    pub autopilot_system_id: u8,
    /// Samples the ingest-to-scorer queue holds; when full the newest sample is dropped and
    /// counted.
    pub queue_capacity: usize,
    /// A message group (position, airspeed, air data) older than this makes samples stale, s.
    pub stale_s: f64,
    /// A longer silence between samples restarts the window, s.
    pub max_gap_s: f64,
}

impl Default for IngestConfig {
    fn default() -> Self {
        IngestConfig {
            listen: "udpin:127.0.0.1:14550".into(),
            autopilot_system_id: 1,
            queue_capacity: 4096,
            stale_s: 0.5,
            max_gap_s: 0.25,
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
}

impl Default for ScorerConfig {
    fn default() -> Self {
        ScorerConfig {
            max_age_s: 0.5,
            summary_interval_s: 60.0,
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
}

impl Default for AlertConfig {
    fn default() -> Self {
        AlertConfig {
            file: PathBuf::from("damage-monitor-alerts.jsonl"),
            repeat_interval_s: 5.0,
            system_id: 1,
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
    /// Values out of range.
    #[error("config {path}: {}", problems.join("; "))]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Every problem found.
        problems: Vec<String>,
    },
}

/// Parse `udpin:HOST:PORT`.
pub fn parse_listen(s: &str) -> Result<SocketAddr, String> {
    let Some(addr) = s.strip_prefix("udpin:") else {
        return Err(format!("ingest.listen `{s}`: expected udpin:HOST:PORT"));
    };
    addr.parse()
        .map_err(|e| format!("ingest.listen `{s}`: {e}"))
}

impl Config {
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
        if self.alerts.file.as_os_str().is_empty() {
            p.push("alerts.file must name a file".into());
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
    }

    #[test]
    fn unknown_keys_and_bad_values_are_all_reported() {
        let e =
            Config::from_toml_str("[ingest]\nlisten_port = 5\n", Path::new("a.toml")).unwrap_err();
        assert!(e.to_string().contains("listen_port"), "{e}");
        let e = Config::from_toml_str(
            "[ingest]\nlisten = \"tcp:1.2.3.4\"\nqueue_capacity = 0\n[scorer]\nmax_age_s = -1\n",
            Path::new("b.toml"),
        )
        .unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("b.toml")
                && s.contains("udpin")
                && s.contains("queue_capacity")
                && s.contains("max_age_s"),
            "{s}"
        );
    }
}

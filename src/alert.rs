//! Pilot alerts: the durable JSON-lines alert log (fsynced before an alert counts as sent), and
//! the MAVLink frames the daemon sends (STATUSTEXT alerts, its own HEARTBEAT).

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavSeverity,
    MavState, MavType, NAMED_VALUE_FLOAT_DATA, STATUSTEXT_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use serde::{Deserialize, Serialize};

use crate::scorer::{Detection, MonitorState};
use crate::telemetry::DamageCase;

/// MAVLink component id of the daemon (MAV_COMP_ID_ONBOARD_COMPUTER).
pub const COMPONENT_ID: u8 = 191;

/// One line of the alert log: a JSON object tagged by `kind`.
///
/// ```text
/// {"kind":"damage","time_unix_s":1765900000.12,"class":"wing","probability":0.83,"telemetry_t_s":5.15,"text":"DAMAGE wing p=0.83"}
/// {"kind":"state","time_unix_s":1765900000.02,"state":"MONITORING","text":"DMGMON MONITORING"}
/// {"kind":"model","time_unix_s":1765900000.40,"model":1,"grid_hz":50.0,"text":"DMGMON MODEL 1 50HZ"}
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum AlertRecord {
    /// A damage alert, written (and fsynced) before its STATUSTEXT is sent.
    Damage {
        /// Wall-clock time, seconds since the Unix epoch.
        time_unix_s: f64,
        /// The damage class.
        class: DamageCase,
        /// Its probability in the window that fired the rule.
        probability: f32,
        /// Telemetry time of that window's last sample, s.
        telemetry_t_s: f64,
        /// The STATUSTEXT text sent.
        text: String,
    },
    /// A change of the monitor's state (other than to ALERT, which a damage line records).
    State {
        /// Wall-clock time, seconds since the Unix epoch.
        time_unix_s: f64,
        /// The state entered.
        #[serde(with = "state_name")]
        state: MonitorState,
        /// The STATUSTEXT text sent.
        text: String,
    },
    /// The model the daemon scores with: its first choice, when that is not the first model
    /// (an INFO STATUSTEXT), or a change of model when the stream changed (a WARNING; the
    /// window fills again).
    Model {
        /// Wall-clock time, seconds since the Unix epoch.
        time_unix_s: f64,
        /// The model's index in the configuration's order (0: `model.path`).
        model: usize,
        /// Its grid rate, Hz.
        grid_hz: f64,
        /// The STATUSTEXT text sent.
        text: String,
    },
}

impl AlertRecord {
    /// The line of a change to model `model` (grid `grid_hz`) at `time_unix_s`.
    pub fn model(model: usize, grid_hz: f64, time_unix_s: f64) -> AlertRecord {
        let mut text = format!("DMGMON MODEL {model} {grid_hz:.0}HZ");
        text.truncate(50);
        AlertRecord::Model {
            time_unix_s,
            model,
            grid_hz,
            text,
        }
    }

    /// The line of a damage alert at `time_unix_s`.
    pub fn damage(d: &Detection, time_unix_s: f64) -> AlertRecord {
        AlertRecord::Damage {
            time_unix_s,
            class: d.class,
            probability: d.probability,
            telemetry_t_s: d.telemetry_t_s,
            text: damage_text(d),
        }
    }

    /// The line of a state change at `time_unix_s`.
    pub fn state(s: MonitorState, time_unix_s: f64) -> AlertRecord {
        AlertRecord::State {
            time_unix_s,
            state: s,
            text: state_text(s),
        }
    }

    /// The STATUSTEXT text the line records.
    pub fn text(&self) -> &str {
        match self {
            AlertRecord::Damage { text, .. }
            | AlertRecord::State { text, .. }
            | AlertRecord::Model { text, .. } => text,
        }
    }
}

/// Every line of an alert log, parsed; a line that is not a record (a torn last line after a
/// power cut) is returned as its error with the line number.
pub fn read_log(
    text: &str,
) -> impl Iterator<Item = Result<AlertRecord, (usize, serde_json::Error)>> + '_ {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| (i + 1, e)))
}

/// [`MonitorState`] by its [`MonitorState::name`].
mod state_name {
    use serde::{Deserialize, Deserializer, Serializer};

    use crate::scorer::MonitorState;

    pub fn serialize<S: Serializer>(s: &MonitorState, ser: S) -> Result<S::Ok, S::Error> {
        ser.serialize_str(s.name())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<MonitorState, D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        MonitorState::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| serde::de::Error::custom(format!("unknown monitor state `{s}`")))
    }
}

/// The text of a damage alert: "DAMAGE wing p=0.83" (at most 50 characters, never ending in a
/// tab).
pub fn damage_text(d: &Detection) -> String {
    let mut t = format!("DAMAGE {} p={:.2}", d.class.name(), d.probability);
    t.truncate(50);
    t
}

/// The text of a state change: "DMGMON MONITORING".
pub fn state_text(s: MonitorState) -> String {
    format!("DMGMON {}", s.name())
}

/// STATUSTEXT severity of a state change.
pub fn state_severity(s: MonitorState) -> MavSeverity {
    match s {
        MonitorState::Alert => MavSeverity::MAV_SEVERITY_CRITICAL,
        MonitorState::Degraded | MonitorState::OutOfEnvelope => MavSeverity::MAV_SEVERITY_WARNING,
        MonitorState::WarmingUp | MonitorState::Monitoring => MavSeverity::MAV_SEVERITY_NOTICE,
    }
}

/// Builds every MAVLink frame the daemon sends, as system `system_id`, component
/// [`COMPONENT_ID`], with one running sequence number; with a key ([`Framer::signed`]) every
/// frame carries a MAVLink 2 signature, so an autopilot that requires signing accepts it.
pub struct Framer {
    system_id: u8,
    sequence: u8,
    signing: Option<mavlink::SigningData>,
}

impl std::fmt::Debug for Framer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Framer")
            .field("system_id", &self.system_id)
            .field("sequence", &self.sequence)
            .field("signed", &self.signing.is_some())
            .finish()
    }
}

impl Framer {
    /// Unsigned frames from `system_id`; the first has sequence number 0.
    pub fn new(system_id: u8) -> Framer {
        Framer {
            system_id,
            sequence: 0,
            signing: None,
        }
    }

    /// Sign every frame with this 32-byte key (link id 0; the signature timestamp is the
    /// crate's: 10 us units since 2015, never repeating).
    pub fn signed(mut self, key: [u8; 32]) -> Framer {
        self.signing = Some(mavlink::SigningData::from_config(
            mavlink::SigningConfig::new(key, 0, true, false),
        ));
        self
    }

    /// Whether frames are signed.
    pub fn is_signed(&self) -> bool {
        self.signing.is_some()
    }

    /// Append one frame of `msg` to `out`, taking the next sequence number.
    pub fn encode_into(&mut self, msg: &MavMessage, out: &mut Vec<u8>) {
        let header = MavHeader {
            system_id: self.system_id as u32,
            component_id: COMPONENT_ID,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        // Writing into a Vec cannot fail.
        let _ = mavlink::write_versioned_msg_signed(
            out,
            MavlinkVersion::V2,
            header,
            msg,
            self.signing.as_ref(),
        );
    }

    fn encode(&mut self, msg: &MavMessage) -> Vec<u8> {
        let mut buf = Vec::with_capacity(80);
        self.encode_into(msg, &mut buf);
        buf
    }

    /// A STATUSTEXT frame (the text cut to 50 bytes, trailing tabs removed).
    pub fn statustext(&mut self, severity: MavSeverity, text: &str) -> Vec<u8> {
        let mut bytes = [0u8; 50];
        let t = text.trim_end_matches('\t').as_bytes();
        let n = t.len().min(50);
        bytes[..n].copy_from_slice(&t[..n]);
        let msg = MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: bytes.into(),
        });
        self.encode(&msg)
    }

    /// The daemon's HEARTBEAT (an onboard controller, no autopilot).
    pub fn heartbeat(&mut self, state: MonitorState) -> Vec<u8> {
        let system_status = match state {
            MonitorState::Alert => MavState::MAV_STATE_CRITICAL,
            MonitorState::Degraded | MonitorState::WarmingUp => MavState::MAV_STATE_STANDBY,
            // Still scoring, with a warning on STATUSTEXT.
            MonitorState::Monitoring | MonitorState::OutOfEnvelope => MavState::MAV_STATE_ACTIVE,
        };
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status,
            mavlink_version: 3,
        });
        self.encode(&msg)
    }

    /// One NAMED_VALUE_FLOAT frame per class probability ([`PROBABILITY_NAMES`]); with a
    /// model that has an envelope one more, [`ENVELOPE_NAME`], carrying how near its limit the
    /// window's envelope statistic is (1: at the limit); and with a weight check whose average
    /// is ready one more, [`WEIGHT_NAME`], the weight the flight implies in lb (the envelope
    /// holds a flight whose average leaves the model's range, shown by `validate`). Appended
    /// to `out` (one datagram).
    pub fn probabilities(
        &mut self,
        proba: &[f32],
        envelope_ratio: Option<f32>,
        implied_weight_lb: Option<f32>,
        time_boot_ms: u32,
        out: &mut Vec<u8>,
    ) {
        let env = envelope_ratio.map(|r| (ENVELOPE_NAME, r));
        let weight = implied_weight_lb.map(|w| (WEIGHT_NAME, w));
        let named = PROBABILITY_NAMES.iter().copied().zip(proba.iter().copied());
        for (name, p) in named.chain(env).chain(weight) {
            let mut n = [0u8; 10];
            n[..name.len()].copy_from_slice(name.as_bytes());
            let msg = MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                time_boot_ms,
                value: p,
                name: n.into(),
            });
            self.encode_into(&msg, out);
        }
    }

    /// COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL frames asking `target_system` for each
    /// message the daemon reads ([`TELEMETRY_MESSAGES`]): the telemetry at `rate_hz`, the wind
    /// estimate at [`WIND_REQUEST_HZ`] (or `rate_hz` if lower); appended to `out`. An
    /// autopilot refuses the messages it does not have (PX4 has no AOA_SSA or WIND, ArduPilot
    /// no WIND_COV) and sends the others. With `commands` (a model that reads them), also
    /// [`COMMAND_MESSAGE`] at `rate_hz`.
    pub fn message_intervals(
        &mut self,
        target_system: u8,
        rate_hz: f64,
        commands: bool,
        out: &mut Vec<u8>,
    ) {
        let servo = commands.then_some((COMMAND_MESSAGE.0, COMMAND_MESSAGE.1, true));
        for (id, _, full_rate) in TELEMETRY_MESSAGES.into_iter().chain(servo) {
            let hz = if full_rate {
                rate_hz
            } else {
                rate_hz.min(WIND_REQUEST_HZ)
            };
            let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: id as f32,
                param2: (1e6 / hz).round() as f32,
                param3: 0.0,
                param4: 0.0,
                param5: 0.0,
                param6: 0.0,
                param7: 0.0,
                command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                target_system,
                target_component: 1,
                confirmation: 0,
            });
            self.encode_into(&msg, out);
        }
    }
}

/// NAMED_VALUE_FLOAT names of the class probabilities, in class order (at most 10 bytes).
pub const PROBABILITY_NAMES: [&str; 6] = [
    "dm_nominal",
    "dm_wing",
    "dm_elev",
    "dm_stab",
    "dm_rudder",
    "dm_tail",
];

/// NAMED_VALUE_FLOAT name of the envelope ratio (see [`Framer::probabilities`]).
pub const ENVELOPE_NAME: &str = "dm_env";

/// NAMED_VALUE_FLOAT name of the implied weight, lb (see [`Framer::probabilities`]).
pub const WEIGHT_NAME: &str = "dm_wt_lb";

/// Messages the daemon reads, for MAV_CMD_SET_MESSAGE_INTERVAL: id, name, and whether it is
/// wanted at the model's rate (the wind estimate changes slowly and is asked for at
/// [`WIND_REQUEST_HZ`]).
pub const TELEMETRY_MESSAGES: [(u32, &str, bool); 6] = [
    (30, "ATTITUDE", true),
    (33, "GLOBAL_POSITION_INT", true),
    (74, "VFR_HUD", true),
    (11020, "AOA_SSA", true),
    (168, "WIND", false),
    (231, "WIND_COV", false),
];

/// The message that carries the autopilot's commands (for a model that reads them): id, name.
pub const COMMAND_MESSAGE: (u32, &str) = (36, "SERVO_OUTPUT_RAW");

/// The rate the wind estimate (WIND, WIND_COV) is asked for, Hz.
pub const WIND_REQUEST_HZ: f64 = 2.0;

/// The append-only alert log. [`AlertLog::append`] returns only after the line is on disk
/// (`fsync`), so an alert reported as sent survives a crash. A device or a pipe
/// (`/dev/null`, a FIFO a logger reads) is written without the sync, which it does not take.
#[derive(Debug)]
pub struct AlertLog {
    path: PathBuf,
    file: File,
    /// False for a device or a pipe.
    sync: bool,
}

impl AlertLog {
    /// Open (creating if needed) the log at `path` for appending.
    ///
    /// # Errors
    /// The I/O error, for example a missing directory or no permission.
    pub fn open(path: &Path) -> std::io::Result<AlertLog> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let sync = file.metadata()?.is_file();
        Ok(AlertLog {
            path: path.to_path_buf(),
            file,
            sync,
        })
    }

    /// Where the log is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Append one record and fsync it.
    ///
    /// # Errors
    /// The I/O error; the alert then does not count as sent.
    pub fn append(&mut self, r: &AlertRecord) -> std::io::Result<()> {
        let mut line = serde_json::to_vec(r).map_err(std::io::Error::other)?;
        line.push(b'\n');
        self.file.write_all(&line)?;
        if self.sync {
            self.file.sync_data()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::{Counters, decode_mavlink};

    #[test]
    fn out_of_envelope_is_a_warning_with_its_own_line_and_named_value() {
        assert_eq!(
            state_severity(MonitorState::OutOfEnvelope),
            MavSeverity::MAV_SEVERITY_WARNING
        );
        assert_eq!(
            state_text(MonitorState::OutOfEnvelope),
            "DMGMON OUT_OF_ENVELOPE"
        );
        let rec = AlertRecord::state(MonitorState::OutOfEnvelope, 1.0);
        let line = serde_json::to_string(&rec).unwrap();
        assert!(line.contains("\"OUT_OF_ENVELOPE\""), "{line}");
        assert_eq!(serde_json::from_str::<AlertRecord>(&line).unwrap(), rec);
        let mut f = Framer::new(1);
        let (mut plain, mut with) = (Vec::new(), Vec::new());
        f.probabilities(&[0.1; 6], None, None, 1000, &mut plain);
        f.probabilities(&[0.1; 6], Some(1.5), Some(61.25), 1000, &mut with);
        let mut counters = crate::ingest::Counters::default();
        let mut names = Vec::new();
        crate::ingest::split_frames(&with, false, 1, &mut counters, |_, _, m| {
            if let MavMessage::NAMED_VALUE_FLOAT(d) = m {
                let n: Vec<u8> = d.name.iter().copied().take_while(|&b| b != 0).collect();
                names.push((String::from_utf8(n).unwrap(), d.value));
            }
        });
        assert_eq!(names.len(), 8, "{names:?}");
        assert_eq!(names[6], (ENVELOPE_NAME.to_string(), 1.5));
        assert_eq!(names[7], (WEIGHT_NAME.to_string(), 61.25));
        assert!(with.len() > plain.len());
    }

    #[test]
    fn an_alert_log_on_dev_null_takes_every_line() {
        // fsync fails on a device (EINVAL): a log pointed at /dev/null must not count every
        // alert as unlogged.
        let mut log = AlertLog::open(Path::new("/dev/null")).unwrap();
        let rec = AlertRecord::state(MonitorState::Monitoring, 1.0);
        assert!(log.append(&rec).is_ok());
    }

    #[test]
    fn statustext_decodes_with_the_mavlink_crate_and_fits_50_characters() {
        let d = Detection {
            class: DamageCase::Stabilizer,
            probability: 0.8349,
            telemetry_t_s: 5.2,
        };
        let text = damage_text(&d);
        assert_eq!(text, "DAMAGE stabilizer p=0.83");
        let f = Framer::new(1).statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &text);
        let mut c = Counters::default();
        let mut got = Vec::new();
        decode_mavlink(&f, 1, &mut c, |h, m| got.push((h, m)));
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].0.component_id, COMPONENT_ID);
        match &got[0].1 {
            MavMessage::STATUSTEXT(s) => {
                assert_eq!(s.severity, MavSeverity::MAV_SEVERITY_CRITICAL);
                assert_eq!(s.text.to_str().unwrap(), text);
            }
            m => panic!("{m:?}"),
        }
        let long = Framer::new(1).statustext(MavSeverity::MAV_SEVERITY_INFO, &"x".repeat(80));
        assert!(long.len() < 80);
    }

    #[test]
    fn signed_frames_verify_with_the_key_and_only_with_it() {
        let key = [0x5a; 32];
        let mut f = Framer::new(1).signed(key);
        assert!(f.is_signed());
        let mut bytes = f.heartbeat(MonitorState::Monitoring);
        bytes.extend(f.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, "DAMAGE wing p=0.90"));
        f.probabilities(&[0.1; 6], None, None, 1000, &mut bytes);
        f.message_intervals(1, 200.0, true, &mut bytes);
        let verify = |k: [u8; 32]| {
            let signing =
                mavlink::SigningData::from_config(mavlink::SigningConfig::new(k, 0, false, false));
            let mut c = Counters::default();
            let mut n = 0;
            crate::ingest::split_frames_signed(
                &bytes,
                false,
                1,
                Some(&signing),
                &mut c,
                |_, _, _| n += 1,
            );
            (n, c)
        };
        let (n, c) = verify(key);
        // Heartbeat, text, 6 probabilities, 6 message rates and SERVO_OUTPUT_RAW's.
        assert_eq!((n, c.bad_signature, c.unsigned), (15, 0, 0), "{c:?}");
        let (n, c) = verify([0x11; 32]);
        assert_eq!((n, c.bad_signature), (0, 15), "{c:?}");
        // Unsigned frames are refused where signing is required.
        let plain = Framer::new(1).heartbeat(MonitorState::Monitoring);
        let signing =
            mavlink::SigningData::from_config(mavlink::SigningConfig::new(key, 0, false, false));
        let mut c = Counters::default();
        crate::ingest::split_frames_signed(&plain, false, 1, Some(&signing), &mut c, |_, _, _| {});
        assert_eq!(c.unsigned, 1, "{c:?}");
    }

    #[test]
    fn the_log_appends_lines_of_json() {
        let dir = std::env::temp_dir().join(format!("dm-alertlog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("alerts.jsonl");
        let _ = std::fs::remove_file(&p);
        let mut log = AlertLog::open(&p).unwrap();
        for k in 0..2 {
            log.append(&AlertRecord::state(MonitorState::Monitoring, k as f64))
                .unwrap();
        }
        let d = Detection {
            class: DamageCase::Rudder,
            probability: 0.625,
            telemetry_t_s: 17.25,
        };
        log.append(&AlertRecord::damage(&d, 3.0)).unwrap();
        log.append(&AlertRecord::model(1, 50.0, 4.0)).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text.lines().count(), 4);
        let v: serde_json::Value = serde_json::from_str(text.lines().nth(3).unwrap()).unwrap();
        assert_eq!(
            (v["kind"].as_str(), v["model"].as_u64()),
            (Some("model"), Some(1))
        );
        let v: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        assert_eq!(v["kind"], "state");
        assert_eq!(v["state"], "MONITORING");
        assert_eq!(v["text"], "DMGMON MONITORING");
        let back: Vec<AlertRecord> = read_log(&text).map(Result::unwrap).collect();
        assert_eq!(back[0], AlertRecord::state(MonitorState::Monitoring, 0.0));
        assert_eq!(back[2], AlertRecord::damage(&d, 3.0));
        assert_eq!(back[2].text(), "DAMAGE rudder p=0.62");
        assert_eq!(back[3], AlertRecord::model(1, 50.0, 4.0));
        assert_eq!(back[3].text(), "DMGMON MODEL 1 50HZ");
        let torn = format!("{text}{{\"kind\":\"dam");
        let last = read_log(&torn).last().unwrap();
        assert_eq!(last.unwrap_err().0, 5);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

//! The model file: versioned, self-describing, checksummed.
//!
//! # Layout
//!
//! ```text
//! offset  size  field
//! 0       8     magic  b"DMGMODEL"
//! 8       2     format version, u16 little-endian (FORMAT_VERSION)
//! 10      2     flags, u16 little-endian, zero
//! 12      8     payload length in bytes, u64 little-endian
//! 20      4     CRC-32 (IEEE 802.3, as zlib's crc32) of the payload bytes, u32 little-endian
//! 24      n     payload: the [`Model`] encoded with postcard; in versions 4 to 6, followed
//!               by its `Option<Envelope>` (postcard); in versions 5 and 6, then by its
//!               [`Extensions`] (postcard): the command channels' window and recent scales
//!               and the recent block's reference; in versions 6 and 7, then by the
//!               response block's span in samples (postcard `u32`); in version 7, then by
//!               each class's own alert rule ([`Rule::classes`], postcard
//!               `Vec<Option<ClassRule>>`, one per class); in version 8, then by the air
//!               gate and its rough-air member ([`Gated`]: the [`Gate`], postcard, then the
//!               member's own whole model file, postcard bytes); in version 9, instead,
//!               by whether the response fit takes the airflow angles
//!               ([`FeatureSpec::response_airflow`], postcard `bool`), whether the model
//!               is gated (postcard `bool`) and, if it is, the gate and the member as in
//!               version 8; in versions 10 to 12, then by its implied-weight test
//!               (`Option<WeightCheck>`, postcard); in versions 11 and 12, then by its
//!               short-change block ([`Short`], postcard); in version 12, then by the sums
//!               its rule holds classes to ([`Sums`], postcard)
//! ```
//!
//! A model without an envelope and with a feature kind version 3 knew is written as version 3,
//! byte for byte as before envelopes existed, so the shipped paper models are unchanged; one
//! that reads the autopilot's commands ([`ChannelSet::WithCommands`], named in its channel
//! list) or measures its recent block from the mean before it as version 5, or as version 6
//! when its response block is fitted over a span of its own, or as version 7 when a class is
//! held to an alert rule of its own, or as version 8 when it is gated ([`Gated`]), or as version
//! 9 when its response fit takes the airflow angles, or as version 10 when it carries a
//! [`WeightCheck`], or as version 11 when it (or its rough-air member) has a short-change block
//! ([`FeatureSpec::short_rows`]); any other as version 4. All nine are read.
//!
//! # Warning: do not reorder fields
//!
//! postcard encodes struct fields in declaration order with no names. Reordering, removing or
//! inserting a field of [`Model`] or of any type inside it changes the format: bump
//! [`FORMAT_VERSION`] when you do.
//!
//! A file is refused at load, with a [`LoadError`] saying which, when it is truncated, has the
//! wrong magic or version, fails its checksum, does not decode, names other channels or classes
//! than this build's, or has inconsistent dimensions.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::envelope::{Envelope, EnvelopeStats, WeightCheck};
use super::forest::Forest;
use super::gate::{Gate, ROUGH};
use super::pca::Projection;
use super::rule::{ClassRule, MAX_CLASSES, Rule, SumRule};
use crate::features::{ChannelSet, FeatureSpec, N_RESPONSE, RecentReference};
use crate::telemetry::DamageCase;
use crate::telemetry::{N_CHANNELS, N_COMMANDS, N_KINEMATIC};

/// File magic.
pub const MAGIC: [u8; 8] = *b"DMGMODEL";
/// The version of models whose response fit takes the
/// airflow angles ([`FeatureSpec::response_airflow`]), gated or not.
pub const FORMAT_VERSION_AIRFLOW: u16 = 9;
/// Version of the layout and of the payload's field order: models whose rule holds a class to
/// a sum ([`Rule::has_sums`]), in either member.
pub const FORMAT_VERSION: u16 = 12;
/// The version of models with a short-change block ([`FeatureSpec::short_rows`]), in either
/// member, and no sums in their rules (still written and read).
pub const FORMAT_VERSION_SHORT: u16 = 11;
/// The version of models with an implied-weight test ([`WeightCheck`]) and no short-change
/// block (still written and read).
pub const FORMAT_VERSION_WEIGHT: u16 = 10;
/// The version of gated models ([`Gated`]) whose fit does not take the airflow angles (still
/// written and read).
pub const FORMAT_VERSION_GATED: u16 = 8;
/// The version of models with a class held to an alert rule of its own ([`Rule::classes`])
/// (still written and read).
pub const FORMAT_VERSION_CLASS_RULES: u16 = 7;
/// The version of models whose response block is fitted over a span of its own
/// ([`FeatureSpec::response_samples`]) and whose rule is one for every class (still written
/// and read).
pub const FORMAT_VERSION_SPAN: u16 = 6;
/// The version of models that read the commands (or measure the recent block from the mean)
/// with the response block over the recent block (still written and read).
pub const FORMAT_VERSION_COMMANDS: u16 = 5;
/// The version of models of the kinematic channels with an [`Envelope`] or the flight
/// features (still written and read).
pub const FORMAT_VERSION_KINEMATIC: u16 = 4;
/// The version of models without an envelope (still written and read).
pub const FORMAT_VERSION_NO_ENVELOPE: u16 = 3;
/// Header length in bytes.
pub const HEADER_LEN: usize = 24;

/// A channel as the model knows it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChannelInfo {
    /// Machine name with unit suffix ([`crate::telemetry::Channel::name`]).
    pub name: String,
    /// Unit ([`crate::telemetry::Channel::unit`]).
    pub unit: String,
}

/// Where the model came from: enough to regenerate it exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Crate version that trained it.
    pub crate_version: String,
    /// Seed of the training flights' design.
    pub train_seed: u64,
    /// Seed of the validation flights' design.
    pub validation_seed: u64,
    /// Seed of the test flights' design.
    pub test_seed: u64,
    /// Seed of the forest.
    pub forest_seed: u64,
    /// Flights per class in the training set.
    pub train_flights_per_class: u32,
    /// Flights per class in the validation set.
    pub validation_flights_per_class: u32,
    /// Flights per class in the test set.
    pub test_flights_per_class: u32,
    /// Training windows (rows of the PCA matrix).
    pub train_windows: u32,
    /// Earliest damage onset of the training flights, s.
    pub onset_min_s: f64,
    /// Latest damage onset of the training flights, s (equal to the earliest in the paper's
    /// protocol).
    pub onset_max_s: f64,
    /// Length of the training flights, s.
    pub duration_s: f64,
    /// Training windows end at these offsets from the onset, s (where they fit in the flight).
    pub window_offsets_s: Vec<f64>,
    /// And before the onset, every this many seconds back from it.
    pub pre_onset_step_s: f64,
    /// Cumulative variance explained by the kept components.
    pub cpve: f64,
    /// CPVE threshold used to pick the number of components.
    pub cpve_threshold: f64,
    /// Out-of-bag error of the forest, per window.
    pub oob_error: f64,
    /// Turbulence in the training, validation and test flights.
    pub turbulence: String,
    /// Sensor noise in the training, validation and test flights.
    pub sensor_noise: bool,
}

/// The model's evaluation on its test seed (the metrics of `evaluate`'s metrics.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Test flights.
    pub flights: u32,
    /// Fraction classified correctly.
    pub accuracy: f64,
    /// Damaged flights with no alert.
    pub false_negatives: u32,
    /// Alerts before onset or on nominal flights.
    pub false_alarms: u32,
    /// Mean detection time per damage class ([`DamageCase::DAMAGED`] order), s.
    pub mean_detection_s: Vec<f64>,
    /// Confusion counts, true class (row) by predicted class (column), [`DamageCase::ALL`]
    /// order, then a last column of flights whose first alert was a false alarm (counted there
    /// instead of under the class it named). Files written before that column existed have
    /// none, their false alarms under the class named.
    pub confusion: Vec<Vec<u32>>,
}

/// A trained damage model: everything the scorer needs, and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Model {
    /// The telemetry channels, in feature order.
    pub channels: Vec<ChannelInfo>,
    /// Sample rate the model's windows are on, Hz.
    pub sample_rate_hz: f64,
    /// Window length, s.
    pub window_s: f64,
    /// Scoring period, s (0.05: 20 Hz).
    pub tick_period_s: f64,
    /// Window -> features (encoded in the payload as before the command channels existed, the
    /// rest in a version 5 file's [`Extensions`]).
    #[serde(with = "wire_features")]
    pub features: FeatureSpec,
    /// Features -> principal component scores.
    pub projection: Projection,
    /// Scores -> class votes.
    pub forest: Forest,
    /// Votes -> alert.
    pub rule: Rule,
    /// Class names, in the forest's class order.
    pub classes: Vec<String>,
    /// Training provenance.
    pub provenance: Provenance,
    /// Evaluation on the test seed.
    pub evaluation: Option<EvalSummary>,
    /// The nominal envelope (format version 4; encoded after the rest, see the module docs).
    #[serde(skip)]
    pub envelope: Option<Envelope>,
    /// The air gate and the rough-air member (format version 8; encoded after the rest): the
    /// model itself is then the calm-air member.
    #[serde(skip)]
    pub gated: Option<Gated>,
    /// The implied-weight test (format version 10; encoded after the rest).
    #[serde(skip)]
    pub weight_check: Option<WeightCheck>,
}

/// A gated model's rough-air member and the gate that chooses it ([`super::gate`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Gated {
    /// How a window's member is chosen.
    pub gate: Gate,
    /// The member for rough air: a whole model of the same grid, window, tick, channels and
    /// classes, itself not gated.
    pub rough: Box<Model>,
}

/// What a version 12 file adds last: the sums of its rule ([`Rule::sum`] and
/// [`Rule::sum_classes`], one entry per class).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sums {
    /// The sum every class without a rule of its own is held to.
    pub shared: Option<SumRule>,
    /// Each class's own sum, in class order.
    pub classes: Vec<Option<SumRule>>,
}

/// What a version 11 or 12 file adds after the weight check: the short-change block.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Short {
    /// Lags (0: none).
    pub rows: u32,
    /// Samples between lags.
    pub step: u32,
    /// Weight.
    pub weight: f32,
    /// Per-channel divisors.
    pub scales: [f32; N_CHANNELS],
}

/// What a version 5 or 6 file adds after the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Extensions {
    /// The command channels' window-block scales (unit for a model that does not read them).
    pub command_scales: [f32; N_COMMANDS],
    /// Their recent-block scales.
    pub command_recent_scales: [f32; N_COMMANDS],
    /// What the recent block's changes are measured from.
    pub recent_reference: RecentReference,
    /// The response block's weight (0: none) and scales.
    pub response: (f32, [f32; N_RESPONSE]),
}

/// The payload's encoding of a [`FeatureSpec`]: its fields in their order of format versions
/// 3 and 4, the scales of the kinematic channels only. The channel set and the commands' scales
/// are not in it: a version 5 file gives them after the envelope; decoded, a spec reads the
/// kinematic channels with unit scales for the commands.
mod wire_features {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use crate::features::{ChannelSet, FeatureKind, FeatureSpec};
    use crate::telemetry::{N_CHANNELS, N_KINEMATIC};

    #[derive(Serialize, Deserialize)]
    struct Wire {
        kind: FeatureKind,
        window_samples: usize,
        scales: [f32; N_KINEMATIC],
        recent_samples: usize,
        recent_weight: f32,
        recent_scales: [f32; N_KINEMATIC],
        long_stride: usize,
    }

    fn kinematic(v: &[f32; N_CHANNELS]) -> [f32; N_KINEMATIC] {
        std::array::from_fn(|k| v[k])
    }

    fn widened(v: [f32; N_KINEMATIC]) -> [f32; N_CHANNELS] {
        std::array::from_fn(|k| if k < N_KINEMATIC { v[k] } else { 1.0 })
    }

    pub fn serialize<S: Serializer>(f: &FeatureSpec, s: S) -> Result<S::Ok, S::Error> {
        Wire {
            kind: f.kind,
            window_samples: f.window_samples,
            scales: kinematic(&f.scales),
            recent_samples: f.recent_samples,
            recent_weight: f.recent_weight,
            recent_scales: kinematic(&f.recent_scales),
            long_stride: f.long_stride,
        }
        .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<FeatureSpec, D::Error> {
        let w = Wire::deserialize(d)?;
        Ok(FeatureSpec {
            kind: w.kind,
            window_samples: w.window_samples,
            scales: widened(w.scales),
            recent_samples: w.recent_samples,
            recent_weight: w.recent_weight,
            recent_scales: widened(w.recent_scales),
            long_stride: w.long_stride,
            channels: ChannelSet::Kinematic,
            recent_reference: crate::features::RecentReference::First,
            response_weight: 0.0,
            response_scales: [1.0; crate::features::N_RESPONSE],
            response_samples: 0,
            response_airflow: false,
            short_rows: 0,
            short_step: 1,
            short_weight: 1.0,
            short_scales: [1.0; N_CHANNELS],
        })
    }
}

/// What is wrong with a window, tick period and sample rate, if anything: the scorer scores
/// the window ending at every whole multiple of the tick period, and training and evaluation
/// label the k-th window by `window_s + k * tick_period_s`, so the window must be a whole
/// number of tick periods, and a tick period at least one sample long.
pub fn schedule_problem(window_s: f64, tick_period_s: f64, sample_rate_hz: f64) -> Option<String> {
    let periods = window_s / tick_period_s;
    if !(periods.is_finite() && (periods - periods.round()).abs() < 1e-6 && periods >= 1.0) {
        return Some(format!(
            "the {window_s} s window is not a whole number of {tick_period_s} s tick periods"
        ));
    }
    if tick_period_s * sample_rate_hz < 1.0 - 1e-9 {
        return Some(format!(
            "the tick period {tick_period_s} s is shorter than one sample at {sample_rate_hz} Hz"
        ));
    }
    None
}

/// Why a model file was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoadError {
    /// The file could not be read.
    #[error("cannot read model file: {0}")]
    Io(#[from] std::io::Error),
    /// Shorter than its header or than the payload length it declares.
    #[error("model file is truncated: {len} bytes, expected {expected}")]
    Truncated {
        /// Bytes present.
        len: usize,
        /// Bytes needed.
        expected: usize,
    },
    /// Not a model file.
    #[error("not a damage-monitor model file (magic {found:02x?}, expected \"DMGMODEL\")")]
    BadMagic {
        /// The first bytes found.
        found: [u8; 8],
    },
    /// A format this build does not read.
    #[error(
        "model file format version {found}; this build reads versions {FORMAT_VERSION_NO_ENVELOPE} to {FORMAT_VERSION}"
    )]
    UnsupportedVersion {
        /// The version found.
        found: u16,
    },
    /// Corrupted payload.
    #[error("model file is corrupted: checksum {calculated:08x}, header says {stored:08x}")]
    Checksum {
        /// CRC-32 of the payload read.
        calculated: u32,
        /// CRC-32 in the header.
        stored: u32,
    },
    /// The payload does not decode.
    #[error("model file payload does not decode: {0}")]
    Decode(String),
    /// Trailing bytes after the payload.
    #[error("model file has {0} bytes after its payload")]
    TrailingBytes(usize),
    /// Channels differ from this build's.
    #[error("model channels do not match this build: {0}")]
    ChannelMismatch(String),
    /// Classes differ from this build's.
    #[error("model classes {found:?} do not match this build's {expected:?}")]
    ClassMismatch {
        /// Classes in the file.
        found: Vec<String>,
        /// Classes this build knows.
        expected: Vec<String>,
    },
    /// Dimensions or parameters are inconsistent.
    #[error("model is inconsistent: {0}")]
    Invalid(String),
}

/// The channels of a set as the model records them.
pub fn channel_infos(set: ChannelSet) -> Vec<ChannelInfo> {
    set.channels()
        .iter()
        .map(|c| ChannelInfo {
            name: c.name().to_string(),
            unit: c.unit().to_string(),
        })
        .collect()
}

/// This build's class names.
pub fn class_names() -> Vec<String> {
    DamageCase::ALL
        .iter()
        .map(|d| d.name().to_string())
        .collect()
}

impl Model {
    /// Check every invariant the scorer relies on.
    ///
    /// # Errors
    /// [`LoadError::ChannelMismatch`], [`LoadError::ClassMismatch`] or [`LoadError::Invalid`].
    pub fn validate(&self) -> Result<(), LoadError> {
        let want = channel_infos(self.features.channels);
        if self.channels != want {
            let found: Vec<String> = self
                .channels
                .iter()
                .map(|c| format!("{} [{}]", c.name, c.unit))
                .collect();
            return Err(LoadError::ChannelMismatch(format!(
                "file has {} channels {:?}, this build expects {} in the order {:?}",
                found.len(),
                found,
                want.len(),
                want.iter().map(|c| c.name.as_str()).collect::<Vec<_>>()
            )));
        }
        if self.classes != class_names() {
            return Err(LoadError::ClassMismatch {
                found: self.classes.clone(),
                expected: class_names(),
            });
        }
        let bad = |m: String| Err(LoadError::Invalid(m));
        if !(self.sample_rate_hz.is_finite()
            && self.sample_rate_hz > 0.0
            && self.sample_rate_hz <= 10_000.0)
        {
            return bad(format!("sample rate {} Hz", self.sample_rate_hz));
        }
        if !(self.tick_period_s.is_finite()
            && self.tick_period_s >= 0.001
            && self.tick_period_s <= 10.0)
        {
            return bad(format!("tick period {} s", self.tick_period_s));
        }
        if !(self.window_s.is_finite() && self.window_s > 0.0) {
            return bad(format!("window {} s", self.window_s));
        }
        if let Some(p) = schedule_problem(self.window_s, self.tick_period_s, self.sample_rate_hz) {
            return bad(p);
        }
        let expect_samples = (self.window_s * self.sample_rate_hz).round() as usize + 1;
        if self.features.window_samples != expect_samples {
            return bad(format!(
                "window of {} samples, but {} s at {} Hz is {expect_samples}",
                self.features.window_samples, self.window_s, self.sample_rate_hz
            ));
        }
        self.features.validate().map_err(LoadError::Invalid)?;
        self.projection
            .validate()
            .map_err(|e| LoadError::Invalid(e.to_string()))?;
        if self.projection.n_features() != self.features.n_features() {
            return bad(format!(
                "projection takes {} features, windows give {}",
                self.projection.n_features(),
                self.features.n_features()
            ));
        }
        self.forest
            .validate()
            .map_err(|e| LoadError::Invalid(e.to_string()))?;
        let inputs = self.projection.n_components() + self.features.n_direct();
        if self.forest.n_features() != inputs {
            return bad(format!(
                "forest takes {} inputs, projection and direct features give {inputs}",
                self.forest.n_features(),
            ));
        }
        if self.forest.n_classes() != self.classes.len() {
            return bad(format!(
                "forest has {} classes, model names {}",
                self.forest.n_classes(),
                self.classes.len()
            ));
        }
        self.rule.validate().map_err(LoadError::Invalid)?;
        if let Some(k) = (self.classes.len()..MAX_CLASSES)
            .find(|&k| self.rule.classes[k].is_some() || self.rule.sum_classes[k].is_some())
        {
            return bad(format!("a rule for class {k} of {}", self.classes.len()));
        }
        if let Some(p) = self
            .envelope
            .as_ref()
            .and_then(|e| e.problem(self.projection.n_components()))
        {
            return bad(p);
        }
        if let Some(p) = self.weight_check.as_ref().and_then(|w| w.problem()) {
            return bad(p);
        }
        if self.weight_check.is_some() && self.envelope.is_none() {
            return bad("a weight check is part of an envelope: the model has none".into());
        }
        if let Some(g) = &self.gated {
            if let Some(p) = g.gate.problem() {
                return bad(p);
            }
            if !self.features.channels.commands() {
                return bad("a gated model must read the autopilot's commands".into());
            }
            let r = &g.rough;
            if r.gated.is_some() {
                return bad("the rough-air member is itself gated".into());
            }
            if r.weight_check.is_some() {
                return bad(
                    "the weight check belongs to the gated model, not its rough-air member".into(),
                );
            }
            if r.envelope.is_some() != self.envelope.is_some() {
                return bad(
                    "one member has an envelope and the other none: both or neither".into(),
                );
            }
            if r.channels != self.channels
                || r.classes != self.classes
                || r.sample_rate_hz != self.sample_rate_hz
                || r.window_s != self.window_s
                || r.tick_period_s != self.tick_period_s
            {
                return bad(format!(
                    "the rough-air member ({} Hz, {} s window, {} s tick, {} channels) does not match the calm one ({} Hz, {} s, {} s, {})",
                    r.sample_rate_hz,
                    r.window_s,
                    r.tick_period_s,
                    r.channels.len(),
                    self.sample_rate_hz,
                    self.window_s,
                    self.tick_period_s,
                    self.channels.len()
                ));
            }
            r.validate()?;
        }
        Ok(())
    }

    /// The member that scores windows chosen `k` ([`super::gate::CALM`] or
    /// [`super::gate::ROUGH`]): the rough-air member of a gated model, else the model itself.
    pub fn member(&self, k: u8) -> &Model {
        match &self.gated {
            Some(g) if k == ROUGH => &g.rough,
            _ => self,
        }
    }

    /// Members: 2 for a gated model, else 1.
    pub fn n_members(&self) -> usize {
        if self.gated.is_some() { 2 } else { 1 }
    }

    /// Each member's alert rule, in member order.
    pub fn rules(&self) -> Vec<Rule> {
        (0..self.n_members() as u8)
            .map(|k| self.member(k).rule)
            .collect()
    }

    /// Encode as a model file.
    ///
    /// # Panics
    /// Never for a model built by this crate (postcard encoding of these types cannot fail).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut payload = postcard::to_allocvec(self).expect("postcard encodes the model");
        let version = self.format_version();
        if version != FORMAT_VERSION_NO_ENVELOPE {
            payload.extend(
                postcard::to_allocvec(&self.envelope).expect("postcard encodes the envelope"),
            );
        }
        if version >= FORMAT_VERSION_COMMANDS {
            let tail =
                |v: &[f32]| -> [f32; N_COMMANDS] { std::array::from_fn(|k| v[N_KINEMATIC + k]) };
            let ext = Extensions {
                command_scales: tail(&self.features.scales),
                command_recent_scales: tail(&self.features.recent_scales),
                recent_reference: self.features.recent_reference,
                response: (self.features.response_weight, self.features.response_scales),
            };
            payload.extend(postcard::to_allocvec(&ext).expect("postcard encodes the extensions"));
        }
        if version >= FORMAT_VERSION_SPAN {
            let span = u32::try_from(self.features.response_samples).unwrap_or(u32::MAX);
            payload.extend(postcard::to_allocvec(&span).expect("postcard encodes a u32"));
        }
        if version >= FORMAT_VERSION_CLASS_RULES {
            let own: Vec<Option<ClassRule>> = (0..self.n_classes().min(MAX_CLASSES))
                .map(|k| self.rule.classes[k])
                .collect();
            payload.extend(postcard::to_allocvec(&own).expect("postcard encodes the rules"));
        }
        if version >= FORMAT_VERSION_AIRFLOW {
            let flags = (self.features.response_airflow, self.gated.is_some());
            payload.extend(postcard::to_allocvec(&flags).expect("postcard encodes two bools"));
        }
        if let Some(g) = &self.gated {
            payload.extend(postcard::to_allocvec(&g.gate).expect("postcard encodes the gate"));
            payload.extend(
                postcard::to_allocvec(&g.rough.to_bytes()).expect("postcard encodes bytes"),
            );
        }
        if version >= FORMAT_VERSION_WEIGHT {
            payload.extend(
                postcard::to_allocvec(&self.weight_check).expect("postcard encodes the check"),
            );
        }
        if version >= FORMAT_VERSION_SHORT {
            let short = Short {
                rows: u32::try_from(self.features.short_rows).unwrap_or(u32::MAX),
                step: u32::try_from(self.features.short_step).unwrap_or(u32::MAX),
                weight: self.features.short_weight,
                scales: self.features.short_scales,
            };
            payload.extend(postcard::to_allocvec(&short).expect("postcard encodes the block"));
        }
        if version >= FORMAT_VERSION {
            let sums = Sums {
                shared: self.rule.sum,
                classes: self.rule.sum_classes[..self.n_classes().min(MAX_CLASSES)].to_vec(),
            };
            payload.extend(postcard::to_allocvec(&sums).expect("postcard encodes the sums"));
        }
        let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&version.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        out.extend_from_slice(&payload);
        out
    }

    /// The format version [`Model::to_bytes`] writes: the oldest whose reader understands the
    /// model (3: no envelope, no feature kind newer than it; 5: reads the commands or measures
    /// its recent block from the mean before it; 6: a response span of its own; 7: a class
    /// held to a rule of its own; 8: gated; 9: a response fit with the airflow angles, in
    /// either member; 10: an implied-weight test; 11: a short-change block, in either member;
    /// 12: a class held to a sum, in either member's rule; else 4).
    pub fn format_version(&self) -> u16 {
        let airflow = |m: &Model| m.features.response_airflow;
        let short = |m: &Model| m.features.short_rows > 0;
        let sums = |m: &Model| m.rule.has_sums();
        if sums(self) || self.gated.as_ref().is_some_and(|g| sums(&g.rough)) {
            FORMAT_VERSION
        } else if short(self) || self.gated.as_ref().is_some_and(|g| short(&g.rough)) {
            FORMAT_VERSION_SHORT
        } else if self.weight_check.is_some() {
            FORMAT_VERSION_WEIGHT
        } else if airflow(self) || self.gated.as_ref().is_some_and(|g| airflow(&g.rough)) {
            FORMAT_VERSION_AIRFLOW
        } else if self.gated.is_some() {
            FORMAT_VERSION_GATED
        } else if self.rule.is_per_class() {
            FORMAT_VERSION_CLASS_RULES
        } else if self.features.response_samples != 0 {
            FORMAT_VERSION_SPAN
        } else if self.features.channels.commands()
            || self.features.recent_reference != RecentReference::First
            || self.features.response_weight != 0.0
        {
            FORMAT_VERSION_COMMANDS
        } else if self.envelope.is_none()
            && self.features.kind != crate::features::FeatureKind::Flight
        {
            FORMAT_VERSION_NO_ENVELOPE
        } else {
            FORMAT_VERSION_KINEMATIC
        }
    }

    /// Decode and validate a model file.
    ///
    /// # Errors
    /// A [`LoadError`] saying what is wrong.
    pub fn from_bytes(bytes: &[u8]) -> Result<Model, LoadError> {
        Model::decode(bytes, false)
    }

    /// [`Model::from_bytes`]; a `member` (a gated model's rough-air member) that is itself
    /// gated is refused before its own member is read, so a crafted file cannot nest.
    fn decode(bytes: &[u8], member: bool) -> Result<Model, LoadError> {
        if bytes.len() < HEADER_LEN {
            if bytes.len() >= 8 && bytes[..8] != MAGIC {
                return Err(LoadError::BadMagic {
                    found: bytes[..8].try_into().unwrap_or([0; 8]),
                });
            }
            return Err(LoadError::Truncated {
                len: bytes.len(),
                expected: HEADER_LEN,
            });
        }
        let found: [u8; 8] = bytes[..8].try_into().unwrap_or([0; 8]);
        if found != MAGIC {
            return Err(LoadError::BadMagic { found });
        }
        let version = u16::from_le_bytes([bytes[8], bytes[9]]);
        if !(FORMAT_VERSION_NO_ENVELOPE..=FORMAT_VERSION).contains(&version) {
            return Err(LoadError::UnsupportedVersion { found: version });
        }
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(&bytes[12..20]);
        let len = u64::from_le_bytes(len8);
        let stored = u32::from_le_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
        let expected = (HEADER_LEN as u64).saturating_add(len);
        if (bytes.len() as u64) < expected {
            return Err(LoadError::Truncated {
                len: bytes.len(),
                expected: usize::try_from(expected).unwrap_or(usize::MAX),
            });
        }
        let end = HEADER_LEN + len as usize;
        if bytes.len() > end {
            return Err(LoadError::TrailingBytes(bytes.len() - end));
        }
        let payload = &bytes[HEADER_LEN..end];
        let calculated = crc32fast::hash(payload);
        if calculated != stored {
            return Err(LoadError::Checksum { calculated, stored });
        }
        let (mut model, rest): (Model, &[u8]) =
            postcard::take_from_bytes(payload).map_err(|e| LoadError::Decode(e.to_string()))?;
        let rest = if version >= FORMAT_VERSION_KINEMATIC {
            let (e, rest): (Option<Envelope>, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("envelope: {e}")))?;
            model.envelope = e;
            rest
        } else {
            rest
        };
        let rest = if version >= FORMAT_VERSION_COMMANDS {
            let (ext, rest): (Extensions, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("extensions: {e}")))?;
            // The channel list says which set the model reads (checked by validate).
            if model.channels == channel_infos(ChannelSet::WithCommands) {
                model.features.channels = ChannelSet::WithCommands;
            }
            model.features.scales[N_KINEMATIC..].copy_from_slice(&ext.command_scales);
            model.features.recent_scales[N_KINEMATIC..].copy_from_slice(&ext.command_recent_scales);
            model.features.recent_reference = ext.recent_reference;
            (
                model.features.response_weight,
                model.features.response_scales,
            ) = ext.response;
            rest
        } else {
            rest
        };
        let rest = if version >= FORMAT_VERSION_SPAN {
            let (span, rest): (u32, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("response span: {e}")))?;
            model.features.response_samples = span as usize;
            rest
        } else {
            rest
        };
        let rest = if version >= FORMAT_VERSION_CLASS_RULES {
            let (own, rest): (Vec<Option<ClassRule>>, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("class rules: {e}")))?;
            if own.len() != model.classes.len() || own.len() > MAX_CLASSES {
                return Err(LoadError::Invalid(format!(
                    "{} class rules for {} classes",
                    own.len(),
                    model.classes.len()
                )));
            }
            model.rule.classes[..own.len()].copy_from_slice(&own);
            rest
        } else {
            rest
        };
        let (rest, gated) = if version >= FORMAT_VERSION_AIRFLOW {
            let ((airflow, gated), rest): ((bool, bool), &[u8]) =
                postcard::take_from_bytes(rest)
                    .map_err(|e| LoadError::Decode(format!("response fit and gate flags: {e}")))?;
            model.features.response_airflow = airflow;
            (rest, gated)
        } else {
            (rest, version == FORMAT_VERSION_GATED)
        };
        let rest = if gated {
            // One level only: a member that says it is gated is refused before it is read.
            if member {
                return Err(LoadError::Invalid(
                    "the rough-air member is itself gated (refused before its own member is read)"
                        .into(),
                ));
            }
            let (gate, rest): (Gate, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("gate: {e}")))?;
            let (bytes, rest): (Vec<u8>, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("rough-air member: {e}")))?;
            let rough = Model::decode(&bytes, true).map_err(|e| match e {
                LoadError::Invalid(m) => LoadError::Invalid(format!("rough-air member: {m}")),
                LoadError::Decode(m) => LoadError::Decode(format!("rough-air member: {m}")),
                other => LoadError::Decode(format!("rough-air member: {other}")),
            })?;
            model.gated = Some(Gated {
                gate,
                rough: Box::new(rough),
            });
            rest
        } else {
            rest
        };
        let rest = if version >= FORMAT_VERSION_WEIGHT {
            let (w, rest): (Option<WeightCheck>, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("weight check: {e}")))?;
            model.weight_check = w;
            rest
        } else {
            rest
        };
        let rest = if version >= FORMAT_VERSION_SHORT {
            let (short, rest): (Short, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("short-change block: {e}")))?;
            model.features.short_rows = short.rows as usize;
            model.features.short_step = short.step as usize;
            model.features.short_weight = short.weight;
            model.features.short_scales = short.scales;
            rest
        } else {
            rest
        };
        let rest = if version >= FORMAT_VERSION {
            let (sums, rest): (Sums, &[u8]) = postcard::take_from_bytes(rest)
                .map_err(|e| LoadError::Decode(format!("rule sums: {e}")))?;
            if sums.classes.len() != model.classes.len() || sums.classes.len() > MAX_CLASSES {
                return Err(LoadError::Invalid(format!(
                    "{} class sums for {} classes",
                    sums.classes.len(),
                    model.classes.len()
                )));
            }
            model.rule.sum = sums.shared;
            model.rule.sum_classes[..sums.classes.len()].copy_from_slice(&sums.classes);
            rest
        } else {
            rest
        };
        if !rest.is_empty() {
            return Err(LoadError::Decode(format!(
                "{} bytes after the model in its payload",
                rest.len()
            )));
        }
        model.validate()?;
        Ok(model)
    }

    /// Read and validate a model file.
    ///
    /// # Errors
    /// A [`LoadError`] saying what is wrong.
    pub fn load(path: &Path) -> Result<Model, LoadError> {
        Model::from_bytes(&std::fs::read(path)?)
    }

    /// Samples per window.
    pub fn window_samples(&self) -> usize {
        self.features.window_samples
    }

    /// Number of classes.
    pub fn n_classes(&self) -> usize {
        self.classes.len()
    }
}

/// Buffers for scoring one window, sized once from the model.
#[derive(Debug, Clone)]
pub struct Scratch {
    features: Vec<f32>,
    scores: Vec<f32>,
    /// Class probabilities of the last [`Model::score`].
    pub proba: Vec<f32>,
    /// The envelope statistics of the last [`Model::score`] (models with an envelope).
    pub envelope: Option<EnvelopeStats>,
}

impl Scratch {
    /// Buffers for `model`.
    pub fn new(model: &Model) -> Scratch {
        Scratch {
            features: vec![0.0; model.features.n_features()],
            scores: vec![0.0; model.projection.n_components() + model.features.n_direct()],
            proba: vec![0.0; model.n_classes()],
            envelope: None,
        }
    }

    /// The forest's inputs of the last [`Model::score`]: the principal component scores,
    /// then the direct features ([`FeatureSpec::n_direct`]).
    pub fn scores(&self) -> &[f32] {
        &self.scores
    }
}

impl Model {
    /// Score one window (oldest sample first, [`Model::window_samples`] long): features ->
    /// projection -> forest. The class probabilities land in `scratch.proba`. Allocates
    /// nothing.
    ///
    /// # Panics
    /// If the window has the wrong length or `scratch` was made for another model.
    pub fn score(&self, window: &[crate::telemetry::Sample], scratch: &mut Scratch) {
        crate::features::extract(&self.features, window, &mut scratch.features);
        let k = self.projection.n_components();
        let (scores, direct) = scratch.scores.split_at_mut(k);
        self.projection.project(&scratch.features, scores);
        direct.copy_from_slice(&scratch.features[scratch.features.len() - direct.len()..]);
        self.forest
            .predict_proba(&scratch.scores, &mut scratch.proba);
        scratch.envelope = self.envelope.as_ref().map(|e| {
            EnvelopeStats::of(
                &scratch.features,
                self.projection.mean(),
                &scratch.scores[..k],
                e,
            )
        });
    }
}

#[cfg(test)]
mod tests {
    use super::schedule_problem;

    #[test]
    fn a_model_without_an_envelope_is_written_as_version_3_and_one_with_it_as_version_4() {
        use super::*;
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-bank45.bin");
        let bytes = std::fs::read(path).unwrap();
        let m = Model::from_bytes(&bytes).unwrap();
        assert_eq!(m.envelope, None);
        // Byte for byte what the file holds.
        assert_eq!(m.to_bytes(), bytes);
        let mut e = m.clone();
        e.envelope = Some(Envelope {
            mean: vec![0.0; m.projection.n_components()],
            inv_sd: vec![0.5; m.projection.n_components()],
            spe_limit: 3.0,
            t2_limit: 40.0,
            ticks: 10,
        });
        let b4 = e.to_bytes();
        assert_eq!(u16::from_le_bytes([b4[8], b4[9]]), FORMAT_VERSION_KINEMATIC);
        assert_eq!(Model::from_bytes(&b4).unwrap(), e);
        // A version-3 header on a payload with an envelope: bytes left over, refused.
        let mut wrong = b4.clone();
        wrong[8..10].copy_from_slice(&FORMAT_VERSION_NO_ENVELOPE.to_le_bytes());
        let err = Model::from_bytes(&wrong).unwrap_err().to_string();
        assert!(err.contains("after the model"), "{err}");
        // The flight feature kind without an envelope: version 4 too.
        let mut f = m.clone();
        f.features.kind = crate::features::FeatureKind::Flight;
        let bf = f.to_bytes();
        assert_eq!(u16::from_le_bytes([bf[8], bf[9]]), FORMAT_VERSION_KINEMATIC);
        assert_eq!(Model::from_bytes(&bf).unwrap(), f);
        assert_eq!(f.format_version(), FORMAT_VERSION_KINEMATIC);
        // An envelope that does not fit the projection.
        e.envelope.as_mut().unwrap().inv_sd.pop();
        let err = Model::from_bytes(&e.to_bytes()).unwrap_err().to_string();
        assert!(err.contains("component spreads"), "{err}");
    }

    /// A model that reads the commands is version 5: its channel list names them and their
    /// scales follow the envelope; with either part missing or altered it is refused.
    #[test]
    fn a_model_that_reads_the_commands_is_version_5_and_keeps_their_scales() {
        use super::*;
        use crate::telemetry::N_CHANNELS;
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/models/gtm-bank45.bin");
        let m = Model::from_bytes(&std::fs::read(path).unwrap()).unwrap();
        assert_eq!(m.features.channels, ChannelSet::Kinematic);
        assert_eq!(m.channels.len(), N_KINEMATIC);
        // Widen the model to the commands: features grow by four channels a sample.
        let mut c = m.clone();
        c.features.channels = ChannelSet::WithCommands;
        c.channels = channel_infos(ChannelSet::WithCommands);
        for k in 0..N_COMMANDS {
            c.features.scales[N_KINEMATIC + k] = 1.5 + k as f32;
            c.features.recent_scales[N_KINEMATIC + k] = 0.25 * (1 + k) as f32;
        }
        let n = c.features.n_features();
        assert_eq!(n, m.features.n_features() / N_KINEMATIC * N_CHANNELS);
        let k = m.projection.n_components();
        let mut basis = vec![0.0f32; k * n];
        for i in 0..k {
            basis[i * n + i] = 1.0;
        }
        c.projection = crate::model::pca::Projection::new(vec![0.0; n], basis, k, n).unwrap();
        let b = c.to_bytes();
        assert_eq!(u16::from_le_bytes([b[8], b[9]]), FORMAT_VERSION_COMMANDS);
        let back = Model::from_bytes(&b).unwrap();
        assert_eq!(back, c);
        assert_eq!(back.features.scales[N_KINEMATIC + 3], 4.5);
        assert_eq!(back.features.recent_scales[N_KINEMATIC + 1], 0.5);
        // The same payload under a version-4 header: the extensions are left over.
        let mut v4 = b.clone();
        v4[8..10].copy_from_slice(&FORMAT_VERSION_KINEMATIC.to_le_bytes());
        let err = Model::from_bytes(&v4).unwrap_err().to_string();
        assert!(err.contains("61 bytes after the model"), "{err}");
        // A version-5 header on a version-3 payload: its extensions are missing.
        let k = m.to_bytes();
        let mut payload = k[HEADER_LEN..].to_vec();
        payload.push(0); // no envelope
        let mut wrong = k[..HEADER_LEN].to_vec();
        wrong[8..10].copy_from_slice(&FORMAT_VERSION_COMMANDS.to_le_bytes());
        wrong[12..20].copy_from_slice(&(payload.len() as u64).to_le_bytes());
        wrong[20..24].copy_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        wrong.extend(payload);
        let err = Model::from_bytes(&wrong).unwrap_err().to_string();
        assert!(err.contains("extensions"), "{err}");
        // A kinematic model whose recent block is measured from the mean: version 5 too.
        let mut r = m.clone();
        r.features.recent_reference = RecentReference::Mean;
        assert_eq!(r.format_version(), FORMAT_VERSION_COMMANDS);
        let back = Model::from_bytes(&r.to_bytes()).unwrap();
        assert_eq!(back, r);
        assert_eq!(back.features.channels, ChannelSet::Kinematic);
        // A response block over a span of its own: version 6, the span after the extensions.
        let mut s6 = c.clone();
        s6.features.response_samples = 101;
        let b6 = s6.to_bytes();
        assert_eq!(u16::from_le_bytes([b6[8], b6[9]]), FORMAT_VERSION_SPAN);
        assert_eq!(Model::from_bytes(&b6).unwrap(), s6);
        // Under a version-5 header the span is left over.
        let mut v5 = b6.clone();
        v5[8..10].copy_from_slice(&FORMAT_VERSION_COMMANDS.to_le_bytes());
        let err = Model::from_bytes(&v5).unwrap_err().to_string();
        assert!(err.contains("1 bytes after the model"), "{err}");
        // A class held to its own rule: version 7, the rules last; the paper model too.
        for base in [&m, &s6] {
            let mut s7 = base.clone();
            s7.rule = s7.rule.with_class(1, 0.6, 3).with_class(4, 0.45, 5);
            let b7 = s7.to_bytes();
            assert_eq!(
                u16::from_le_bytes([b7[8], b7[9]]),
                FORMAT_VERSION_CLASS_RULES
            );
            let back = Model::from_bytes(&b7).unwrap();
            assert_eq!(back, s7);
            assert_eq!(back.rule.for_class(4).steps, 5);
            assert_eq!(back.rule.for_class(2).steps, s7.rule.steps);
            // Under a version-6 header the rules are left over.
            let mut v6 = b7.clone();
            v6[8..10].copy_from_slice(&FORMAT_VERSION_SPAN.to_le_bytes());
            let err = Model::from_bytes(&v6).unwrap_err().to_string();
            assert!(err.contains("bytes after the model"), "{err}");
        }
        // Gated: version 8, the gate and the rough member's own file last.
        let mut rough = c.clone();
        rough.rule = rough.rule.with_class(3, 0.3, 2);
        let gate = super::super::gate::Gate {
            channel: crate::telemetry::Channel::ElevatorCommand.index() as u8,
            rise: 3.0,
            fall: 2.5,
        };
        let mut g = c.clone();
        g.gated = Some(Gated {
            gate,
            rough: Box::new(rough.clone()),
        });
        let b8 = g.to_bytes();
        assert_eq!(u16::from_le_bytes([b8[8], b8[9]]), FORMAT_VERSION_GATED);
        let back = Model::from_bytes(&b8).unwrap();
        assert_eq!(back, g);
        assert_eq!(back.member(super::super::gate::ROUGH).rule, rough.rule);
        assert_eq!(back.member(super::super::gate::CALM).rule, c.rule);
        assert_eq!(back.rules(), vec![c.rule, rough.rule]);
        assert_eq!(back.to_bytes(), b8);
        // The response fit with the airflow angles: version 9, alone, as the calm member,
        // as the rough one, or both; under a version-8 header the flags are misread.
        let mut airflow = c.clone();
        airflow.features.response_weight = 5.0;
        airflow.features.response_airflow = true;
        let (n9, k9) = (
            airflow.features.n_features(),
            airflow.projection.n_components(),
        );
        let mut basis = vec![0.0f32; k9 * n9];
        for i in 0..k9 {
            basis[i * n9 + i] = 1.0;
        }
        airflow.projection =
            crate::model::pca::Projection::new(vec![0.0; n9], basis, k9, n9).unwrap();
        assert_eq!(airflow.format_version(), FORMAT_VERSION_AIRFLOW);
        let b9 = airflow.to_bytes();
        let back = Model::from_bytes(&b9).unwrap();
        assert_eq!(back, airflow);
        assert_eq!(back.to_bytes(), b9);
        let mut plain = airflow.clone();
        plain.features.response_airflow = false;
        assert_ne!(plain.to_bytes()[8..10], b9[8..10]);
        for (calm, member) in [(&airflow, &rough), (&c, &airflow), (&airflow, &airflow)] {
            let mut g9 = calm.clone();
            g9.gated = Some(Gated {
                gate,
                rough: Box::new(member.clone()),
            });
            let b = g9.to_bytes();
            let want = if calm.features.response_airflow || member.features.response_airflow {
                FORMAT_VERSION_AIRFLOW
            } else {
                FORMAT_VERSION_GATED
            };
            assert_eq!(u16::from_le_bytes([b[8], b[9]]), want);
            let back = Model::from_bytes(&b).unwrap();
            assert_eq!(back, g9);
            assert_eq!(
                back.member(super::super::gate::ROUGH)
                    .features
                    .response_airflow,
                member.features.response_airflow
            );
            if want == FORMAT_VERSION_AIRFLOW {
                let mut v8 = b.clone();
                v8[8..10].copy_from_slice(&FORMAT_VERSION_GATED.to_le_bytes());
                assert!(Model::from_bytes(&v8).is_err());
            }
        }
        // An implied-weight test: version 10, gated or not; under a version-9 header it is
        // left over, and a bad one is refused.
        let check = WeightCheck {
            coef: [2.7, 0.07, 0.14, 0.004],
            time_constant_s: 10.0,
            min_lb: 30.0,
            max_lb: 72.0,
        };
        let open_envelope = |m: &Model| Envelope {
            mean: vec![0.0; m.projection.n_components()],
            inv_sd: vec![1.0; m.projection.n_components()],
            spe_limit: 1.0,
            t2_limit: 1.0,
            ticks: 3,
        };
        for base in [&airflow, &g] {
            let mut w = base.clone();
            w.weight_check = Some(check.clone());
            // Part of an envelope: refused without one.
            let err = w.validate().unwrap_err().to_string();
            assert!(err.contains("part of an envelope"), "{err}");
            let e = open_envelope(&w);
            w.envelope = Some(e);
            if let Some(x) = &mut w.gated {
                let e = open_envelope(&x.rough);
                x.rough.envelope = Some(e);
                // The gated model's, not its member's.
                let mut bad = w.clone();
                if let Some(y) = &mut bad.gated {
                    y.rough.weight_check = Some(check.clone());
                }
                let err = bad.validate().unwrap_err().to_string();
                assert!(err.contains("not its rough-air member"), "{err}");
            }
            let b = w.to_bytes();
            assert_eq!(u16::from_le_bytes([b[8], b[9]]), FORMAT_VERSION_WEIGHT);
            let back = Model::from_bytes(&b).unwrap();
            assert_eq!(back, w);
            assert_eq!(back.to_bytes(), b);
            let mut v9 = b.clone();
            v9[8..10].copy_from_slice(&FORMAT_VERSION_AIRFLOW.to_le_bytes());
            assert!(Model::from_bytes(&v9).is_err());
            w.weight_check.as_mut().unwrap().max_lb = f64::NAN;
            let err = w.validate().unwrap_err().to_string();
            assert!(err.contains("weight check range"), "{err}");
            // Coefficients that could overflow the running average are refused too.
            w.weight_check = Some(WeightCheck {
                coef: [1e300, 0.0, 0.0, 0.0],
                ..check.clone()
            });
            let err = w.validate().unwrap_err().to_string();
            assert!(err.contains("coefficients"), "{err}");
        }
        // A short-change block: version 11, alone, as the calm member or the rough one; under
        // a version-10 header it is left over, and one longer than the recent block is refused.
        let with_short = |m: &Model| {
            let mut s = m.clone();
            s.features.short_rows = 2;
            s.features.short_step = 5;
            s.features.short_weight = 2.5;
            s.features.short_scales = std::array::from_fn(|k| 0.1 + k as f32);
            // The forest's inputs stay: fewer components, and the direct features.
            let n = s.features.n_features();
            let k = s.forest.n_features() - s.features.n_direct();
            let mut basis = vec![0.0f32; k * n];
            for i in 0..k {
                basis[i * n + i] = 1.0;
            }
            s.projection = crate::model::pca::Projection::new(vec![0.0; n], basis, k, n).unwrap();
            s
        };
        let short = with_short(&c);
        // Scored, the forest gets the scores and then the short block itself.
        let window: Vec<crate::telemetry::Sample> = (0..short.window_samples())
            .map(|i| std::array::from_fn(|ch| ((i * (ch + 1)) % 97) as f64 * 0.01))
            .collect();
        let mut sc = Scratch::new(&short);
        short.score(&window, &mut sc);
        let (k, d) = (short.projection.n_components(), short.features.n_direct());
        assert_eq!(sc.scores().len(), k + d);
        assert_eq!(sc.scores()[k..], sc.features[sc.features.len() - d..]);
        assert!(sc.scores()[k..].iter().any(|v| *v != 0.0));
        let mut short_rough = g.clone();
        if let Some(x) = &mut short_rough.gated {
            *x.rough = with_short(&x.rough);
        }
        let mut short_calm = with_short(&g);
        short_calm.gated = g.gated.clone();
        for s11 in [&short, &short_rough, &short_calm] {
            let b = s11.to_bytes();
            assert_eq!(u16::from_le_bytes([b[8], b[9]]), FORMAT_VERSION_SHORT);
            let back = Model::from_bytes(&b).unwrap();
            assert_eq!(&back, s11);
            assert_eq!(back.to_bytes(), b);
            let mut v10 = b.clone();
            v10[8..10].copy_from_slice(&FORMAT_VERSION_WEIGHT.to_le_bytes());
            let err = Model::from_bytes(&v10).unwrap_err().to_string();
            assert!(err.contains("bytes after the model"), "{err}");
        }
        // A class held to a sum, in the calm member's rule or the rough member's, or one sum
        // for every class: version 12, the sums last.
        let mut sum_calm = short.clone();
        sum_calm.rule = sum_calm.rule.with_class_sum(4, 0.3, 2.5);
        let mut sum_rough = short_rough.clone();
        if let Some(x) = &mut sum_rough.gated {
            x.rough.rule = Rule::summing(0.35, 3.0).with_class(1, 0.75, 2);
        }
        for s12 in [&sum_calm, &sum_rough] {
            let b = s12.to_bytes();
            assert_eq!(u16::from_le_bytes([b[8], b[9]]), FORMAT_VERSION);
            let back = Model::from_bytes(&b).unwrap();
            assert_eq!(&back, s12);
            assert_eq!(back.to_bytes(), b);
            let mut v11 = b.clone();
            v11[8..10].copy_from_slice(&FORMAT_VERSION_SHORT.to_le_bytes());
            assert!(Model::from_bytes(&v11).is_err());
        }
        assert_eq!(
            Model::from_bytes(&sum_calm.to_bytes())
                .unwrap()
                .rule
                .test_for(4),
            crate::model::rule::ClassTest::Sum(SumRule {
                drift: 0.3,
                limit: 2.5
            })
        );
        let mut bad_sum = sum_calm.clone();
        bad_sum.rule.sum_classes[4] = Some(SumRule {
            drift: 0.3,
            limit: -1.0,
        });
        let err = Model::from_bytes(&bad_sum.to_bytes())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("sum limit -1"), "{err}");
        let mut extra_sum = sum_calm.clone();
        extra_sum.rule.sum_classes[7] = Some(SumRule {
            drift: 0.3,
            limit: 1.0,
        });
        let err = extra_sum
            .validate()
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("a rule for class 7 of 6"), "{err}");
        assert_eq!(
            Model::from_bytes(&short.to_bytes())
                .unwrap()
                .features
                .short_scales[N_KINEMATIC + 2],
            short.features.short_scales[N_KINEMATIC + 2]
        );
        let mut long = short.clone();
        long.features.short_step = long.features.recent_samples;
        let err = Model::from_bytes(&long.to_bytes()).unwrap_err().to_string();
        assert!(err.contains("short block"), "{err}");
        // Under a version-7 header the gate is left over.
        let mut v7 = b8.clone();
        v7[8..10].copy_from_slice(&FORMAT_VERSION_CLASS_RULES.to_le_bytes());
        assert!(Model::from_bytes(&v7).is_err());
        // Members that do not match, a kinematic calm member, a gated member: refused.
        let mut bad = g.clone();
        if let Some(x) = &mut bad.gated {
            x.rough.tick_period_s = 0.1;
        }
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("does not match the calm one"), "{err}");
        let mut bad = g.clone();
        if let Some(x) = &mut bad.gated {
            x.rough.gated = Some(Gated {
                gate,
                rough: Box::new(c.clone()),
            });
        }
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("itself gated"), "{err}");
        // Read from a file, a gated member is refused before its own member is read.
        let err = Model::from_bytes(&bad.to_bytes()).unwrap_err().to_string();
        assert!(
            err.contains("refused before its own member is read"),
            "{err}"
        );
        // So is a version-9 member that says it is gated.
        let mut bad9 = bad.clone();
        if let Some(x) = &mut bad9.gated {
            x.rough.features.response_weight = 5.0;
            x.rough.features.response_airflow = true;
            assert_eq!(x.rough.format_version(), FORMAT_VERSION_AIRFLOW);
        }
        let err = Model::from_bytes(&bad9.to_bytes()).unwrap_err().to_string();
        assert!(
            err.contains("refused before its own member is read"),
            "{err}"
        );
        // Both members have an envelope, or neither.
        let mut bad = g.clone();
        if let Some(x) = &mut bad.gated {
            x.rough.envelope = Some(Envelope {
                mean: vec![0.0; x.rough.projection.n_components()],
                inv_sd: vec![1.0; x.rough.projection.n_components()],
                spe_limit: 1.0,
                t2_limit: 1.0,
                ticks: 3,
            });
        }
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("both or neither"), "{err}");
        let mut bad = m.clone();
        bad.gated = Some(Gated {
            gate,
            rough: Box::new(m.clone()),
        });
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("must read the autopilot's commands"), "{err}");
        // A rule for a class the model does not have is refused.
        let mut extra = m.clone();
        extra.rule = extra.rule.with_class(7, 0.6, 3);
        let err = extra.validate().unwrap_err().to_string();
        assert!(err.contains("a rule for class 7 of 6"), "{err}");
    }

    #[test]
    fn the_window_must_be_whole_tick_periods_of_at_least_one_sample() {
        assert_eq!(schedule_problem(5.0, 0.05, 200.0), None);
        assert_eq!(schedule_problem(5.0, 0.05, 50.0), None);
        assert_eq!(schedule_problem(5.0, 0.01, 200.0), None);
        let p = schedule_problem(5.0, 1.0 / 3.3, 200.0).unwrap();
        assert!(p.contains("whole number"), "{p}");
        let p = schedule_problem(5.0, 0.001, 200.0).unwrap();
        assert!(p.contains("shorter than one sample"), "{p}");
    }
}

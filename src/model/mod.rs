//! Inference only: the trained models as loaded on board and evaluated every scorer tick.
//!
//! Nothing here fits anything; the fitting code lives in the `train` module and produces these
//! types, which are the exact layouts the monitor serializes, loads and evaluates.

pub mod envelope;
pub mod file;
pub mod forest;
pub mod gate;
pub mod pca;
pub mod rule;

pub use file::{LoadError, Model, Scratch};

use std::path::{Path, PathBuf};

/// A model that could not be loaded, and where it came from.
#[derive(Debug, thiserror::Error)]
#[error("model {origin}: {source}")]
pub struct ModelError {
    /// The file, or `embedded ...` for the one built in.
    pub origin: String,
    /// Why it was refused.
    #[source]
    pub source: LoadError,
}

/// Name of the embedded anytime model.
pub const DEFAULT_MODEL_NAME: &str = "embedded gtm-bank45-anytime";

/// The model file at `path`, or the embedded anytime model when there is none or it is empty:
/// the one loader of a single model (`bench`, `demo`; [`load_set`] for the daemon's choice).
/// Returns the model and where it came from.
///
/// # Errors
/// [`ModelError`] naming the file (or the embedded model) and the reason.
pub fn load(path: Option<&Path>) -> Result<(Model, String), ModelError> {
    match path.filter(|p| !p.as_os_str().is_empty()) {
        Some(p) => {
            let origin = p.display().to_string();
            Model::load(p)
                .map(|m| (m, origin.clone()))
                .map_err(|source| ModelError { origin, source })
        }
        None => anytime_model()
            .map(|m| (m, DEFAULT_MODEL_NAME.to_string()))
            .map_err(|source| ModelError {
                origin: DEFAULT_MODEL_NAME.into(),
                source,
            }),
    }
}

/// [`load`] of an owned optional path (a configuration's `model.path`).
///
/// # Errors
/// As [`load`].
pub fn load_configured(path: &Option<PathBuf>) -> Result<(Model, String), ModelError> {
    load(path.as_deref())
}

/// Name of the embedded flight model.
pub const FLIGHT_MODEL_NAME: &str = "embedded gtm-flight";

/// Name of the embedded 10 Hz flight model.
pub const RADIO_MODEL_NAME: &str = "embedded gtm-flight-10hz";

/// The models the daemon chooses among, in order of preference, each with where it came from:
/// the file at `path` when there is one (not empty), else the embedded defaults (the flight
/// model, for a stream that carries the autopilot's commands at 25 Hz or more, then the
/// anytime model, for one at 50 Hz or more without them, then the 10 Hz flight model, for the
/// commands at a telemetry radio's rate), then each of `alternatives`.
///
/// # Errors
/// [`ModelError`] naming the first file (or embedded model) that does not load.
pub fn load_set(
    path: Option<&Path>,
    alternatives: &[PathBuf],
) -> Result<Vec<(Model, String)>, ModelError> {
    let mut set = match path.filter(|p| !p.as_os_str().is_empty()) {
        Some(p) => vec![load(Some(p))?],
        None => {
            let named = |m: Result<Model, LoadError>, name: &str| {
                m.map(|m| (m, name.to_string()))
                    .map_err(|source| ModelError {
                        origin: name.into(),
                        source,
                    })
            };
            vec![
                named(flight_model(), FLIGHT_MODEL_NAME)?,
                load(None)?,
                named(radio_model(), RADIO_MODEL_NAME)?,
            ]
        }
    };
    for p in alternatives {
        let origin = format!("{} (model.alternatives)", p.display());
        let m = Model::load(p).map_err(|source| ModelError { origin, source })?;
        set.push((m, p.display().to_string()));
    }
    Ok(set)
}

/// The flight model (`models/gtm-flight.bin`: closed-loop flight under an autopilot, with its
/// commands, gusts, sensor noise and derived air data; a calm-air and a rough-air member),
/// embedded in the build: the daemon's first choice for a stream that carries SERVO_OUTPUT_RAW
/// at its rate ([`load_set`]).
pub const FLIGHT_MODEL: &[u8] = include_bytes!("../../models/gtm-flight.bin");

/// Load the embedded flight model.
///
/// # Errors
/// As [`shipped_model`].
pub fn flight_model() -> Result<Model, LoadError> {
    Model::from_bytes(FLIGHT_MODEL)
}

/// The 10 Hz flight model (`models/gtm-flight-10hz.bin`: the flight model's recipe on a 10 Hz
/// grid and tick, for the stream a telemetry radio carries), embedded in the build: the
/// daemon's choice for a stream with the autopilot's commands too slow for the flight model
/// ([`load_set`]).
pub const RADIO_MODEL: &[u8] = include_bytes!("../../models/gtm-flight-10hz.bin");

/// Load the embedded 10 Hz flight model.
///
/// # Errors
/// As [`shipped_model`].
pub fn radio_model() -> Result<Model, LoadError> {
    Model::from_bytes(RADIO_MODEL)
}

/// The shipped 200 Hz model (`models/gtm-bank45.bin`), embedded in the build.
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../../models/gtm-bank45.bin");

/// Load the embedded shipped model.
///
/// # Errors
/// [`LoadError`] if the embedded bytes do not validate (a build from a damaged checkout).
pub fn shipped_model() -> Result<Model, LoadError> {
    Model::from_bytes(SHIPPED_MODEL)
}

/// The model trained for damage at any time in longer flights
/// (`models/gtm-bank45-anytime.bin`: onsets 5-25 s in 30 s flights, nominal windows every 2.5 s
/// before the onset), embedded in the build; the daemon's default, and the one the soak flies.
pub const ANYTIME_MODEL: &[u8] = include_bytes!("../../models/gtm-bank45-anytime.bin");

/// Load the embedded anytime model.
///
/// # Errors
/// As [`shipped_model`].
pub fn anytime_model() -> Result<Model, LoadError> {
    Model::from_bytes(ANYTIME_MODEL)
}

/// The share of damaged test flights the model card says were alerted with the right class
/// after the onset (the confusion matrix's damaged diagonal over its rows, which count an
/// early alert in their false-alarm column); 1.0 when the model carries no evaluation.
pub fn card_detection_rate(m: &Model) -> f64 {
    let Some(e) = &m.evaluation else { return 1.0 };
    let (mut right, mut all) = (0u64, 0u64);
    for (i, row) in e.confusion.iter().enumerate().skip(1) {
        right += u64::from(row.get(i).copied().unwrap_or(0));
        all += row.iter().map(|&c| u64::from(c)).sum::<u64>();
    }
    if all == 0 {
        1.0
    } else {
        right as f64 / all as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped model file decodes and encodes back to the same bytes (the in-memory
    /// layout, such as the aligned basis blocks, never leaks into the file), and the anytime
    /// and flight models' bases are the half-precision ones they were trained with.
    #[test]
    fn shipped_model_files_write_back_byte_for_byte() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for name in [
            "gtm-bank45.bin",
            "gtm-bank45-anytime.bin",
            "gtm-bank45-50hz.bin",
            "gtm-flight.bin",
        ] {
            let bytes = std::fs::read(dir.join(name)).unwrap();
            let model = Model::from_bytes(&bytes).unwrap();
            assert!(
                model.to_bytes() == bytes,
                "{name} does not write back the same"
            );
            let half = name == "gtm-bank45-anytime.bin" || name == "gtm-flight.bin";
            assert_eq!(model.projection.is_half_precision(), half, "{name}");
        }
    }
}

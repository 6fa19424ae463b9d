//! Inference only: the trained models as loaded on board and evaluated every scorer tick.
//!
//! Nothing here fits anything; the fitting code lives in [`crate::train`] and produces these
//! types, which are the exact layouts the monitor serializes, loads and evaluates.

pub mod file;
pub mod forest;
pub mod pca;
pub mod rule;

pub use file::{LoadError, Model, Scratch};

/// The shipped 200 Hz model (`models/gtm-bank45.bin`), embedded in the build.
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../../models/gtm-bank45.bin");

/// Load the embedded shipped model.
///
/// # Errors
/// [`LoadError`] if the embedded bytes do not validate (a build from a damaged checkout).
pub fn shipped_model() -> Result<Model, LoadError> {
    Model::from_bytes(SHIPPED_MODEL)
}

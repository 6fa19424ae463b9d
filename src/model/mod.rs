//! Inference only: the trained models as loaded on board and evaluated every scorer tick.
//!
//! Nothing here fits anything; the fitting code lives in [`crate::train`] and produces these
//! types, which are the exact layouts the monitor serializes, loads and evaluates.

pub mod file;
pub mod forest;
pub mod pca;
pub mod rule;

pub use file::{LoadError, Model, Scratch};

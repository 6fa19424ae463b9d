//! Fitting only: learning the models of [`crate::model`] from training data.
//!
//! Everything here runs offline; its outputs are the inference types of [`crate::model`], so
//! training and inference share one layout and nothing is converted between them.

pub mod forest;

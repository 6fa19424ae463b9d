//! Fitting only: learning the models of [`crate::model`] from simulated flights.
//!
//! Everything here runs offline; its outputs are the inference types of [`crate::model`], so
//! training and inference share one layout and nothing is converted between them.
//! [`pipeline`] runs the paper's protocol end to end: [`dataset`] (flights and windows),
//! [`pca`], [`forest`], and [`evaluate`] (tick-by-tick traces, threshold search, metrics).

pub mod dataset;
pub mod evaluate;
pub mod forest;
pub mod pca;
pub mod pipeline;
pub mod report;

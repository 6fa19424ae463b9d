//! Fitting only: learning the models of [`crate::model`] from simulated flights.
//!
//! Everything here runs offline; its outputs are the inference types of [`crate::model`], so
//! training and inference share one layout and nothing is converted between them.
//! [`pipeline`] runs the paper's protocol end to end: [`dataset`] (flights and windows),
//! [`pca`], [`forest`], and [`evaluate`] (tick-by-tick traces, threshold search, metrics).
//! [`export`] writes the same training windows, before the PCA, as NumPy files for the peer
//! benchmarks (`benches/peers/`). [`separability`] measures how soon the response block's fit
//! can tell each damage from nominal flight under the autopilot. [`weight`] fits the
//! implied-weight test of a model's envelope, and [`envelope`] refits its limits on the
//! flights it will be used on.

pub mod dataset;
pub mod envelope;
pub mod evaluate;
pub mod export;
pub mod forest;
pub mod pca;
pub mod pipeline;
pub mod report;
pub mod separability;
pub mod weight;

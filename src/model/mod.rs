//! Inference-only model code (what the daemon loads and runs every tick); no fitting here.

pub mod pca;

//! Training-time code only (fitting models from simulator data); never linked into the tick path.

pub mod pca;

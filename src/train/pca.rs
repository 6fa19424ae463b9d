//! PCA fitting (paper section 2.1.2): column-mean centring, principal axes from the SVD of the
//! centred `n x p` window matrix, and the number of components kept by the CPVE rule.
//!
//! # Method
//!
//! The data matrix `X` (`n` windows x `p` features, row-major `f32`) is centred by its column
//! mean in `f64`: `Xc = X - 1 m'`. With `Xc = U S A'` (thin SVD), the principal axes are the
//! columns of `A` and the singular values `s_i` measure the variation along them. The paper
//! keeps the smallest `t` with
//!
//! ```text
//! CPVE(t) = sum_{i<=t} s_i^2 / sum_j s_j^2 >= threshold          (0.99 in the paper: t = 35)
//! ```
//!
//! Two routes compute the axes:
//!
//! * [`fit_pca`], the production route, uses the Gram matrix because `n << p` (4200 x 13013):
//!   `G = Xc Xc'` (`n x n`, lower half only, faer matmul, parallel), then the symmetric
//!   eigendecomposition `G = U L U'`, `s_i = sqrt(l_i)` and `a_i = Xc' u_i / s_i`. The cost is
//!   `n^2 p / 2` multiply-adds for `G` plus `O(n^3)` for the eigendecomposition, and the memory is
//!   the centred copy (`8 n p` bytes) plus a few `n x n` matrices. At 4200 x 13013 on 2 cores it
//!   takes about 9.5 s (2.3 s Gram, 6.7 s eigendecomposition) with a peak RSS of 1.3 GB including
//!   the caller's 0.2 GB of input (`examples/pca_timing.rs`). Squaring the singular values loses
//!   precision for the small ones: the relative accuracy of `s_i` is about
//!   `eps * (s_1 / s_i)^2`, far below anything CPVE can see.
//! * [`fit_pca_thin_svd`] runs faer's thin SVD of `Xc'` directly. It is the exact reference for
//!   the Gram route in tests; it has not been timed at full size.
//!
//! # What counts as a nonzero singular value
//!
//! Both routes report only `s_i` with `s_i^2 > RANK_TOL_FACTOR * max(n, p) * eps * s_1^2`; below
//! that the Gram route cannot tell a singular value from rounding (centring alone makes one
//! singular value exactly zero; the Gram route has been seen to put it near `1e-17 s_1^2`). Each dropped value
//! carries less than that fraction (3e-11 at 4200 x 13013) of the first component's variance.
//!
//! # Determinism
//!
//! The column mean is summed row by row in a fixed order, and each axis is given a sign so that
//! its largest-magnitude entry (the first one, on ties) is positive. faer's products and
//! eigensolver gave identical bits run to run for a fixed machine and rayon thread count (the
//! determinism test, and two full-size runs with equal basis checksums), so the same data gives
//! the same basis bit for bit. faer picks SIMD kernels at run time, so bits can differ between
//! CPUs (AVX2 vs AVX-512); the fit runs on a private pool of [`FAER_TASKS`] threads whatever the
//! caller's pool, so the caller's thread count does not change them.

use std::time::Instant;

/// Threads (and tasks) of the PCA fit, whatever the caller's thread count.
pub const FAER_TASKS: usize = 2;

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatRef, Par, Side};
use rayon::prelude::*;
use thiserror::Error;

use crate::model::pca::{Projection, ProjectionError};

/// Singular values with `s^2 <= RANK_TOL_FACTOR * max(n, p) * f64::EPSILON * s_1^2` are treated
/// as zero.
pub const RANK_TOL_FACTOR: f64 = 10.0;

/// Result of fitting PCA to an `n x p` data matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct PcaFit {
    /// Column mean of the data (length `p`), subtracted before projecting.
    pub mean: Vec<f32>,
    /// The first `n_components` principal axes, row-major `n_components x p`, unit length,
    /// largest-magnitude entry of each positive.
    pub components: Vec<f32>,
    /// All nonzero singular values of the centred data, nonincreasing (for the CPVE plot).
    pub singular_values: Vec<f64>,
    /// `cpve[i] = sum_{k<=i} s_k^2 / sum_k s_k^2`, same length as `singular_values`; the last
    /// entry is exactly 1 on the exact routes (the randomized one stops where its sketch does).
    pub cpve: Vec<f64>,
    /// Number of components kept: the smallest `t` with `cpve[t - 1] >= threshold`, capped by
    /// `max_components`.
    pub n_components: usize,
}

impl PcaFit {
    /// Number of features `p`.
    pub fn n_features(&self) -> usize {
        self.mean.len()
    }

    /// The inference-side projection (mean and kept axes) for the model file.
    ///
    /// # Errors
    ///
    /// None for a `PcaFit` returned by [`fit_pca`] or [`fit_pca_thin_svd`]; a hand-edited one
    /// is checked by [`Projection::new`].
    pub fn to_projection(&self) -> Result<Projection, ProjectionError> {
        Projection::new(
            self.mean.clone(),
            self.components.clone(),
            self.n_components,
            self.n_features(),
        )
    }
}

/// Why PCA could not be fitted.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PcaError {
    /// The data slice does not hold `n * p` values.
    #[error("data has {len} values, expected n x p = {n} x {p}")]
    Shape {
        /// Length of the data slice.
        len: usize,
        /// Declared rows.
        n: usize,
        /// Declared columns.
        p: usize,
    },
    /// Fewer than two rows: no variation to analyse.
    #[error("need at least 2 rows, got {n}")]
    TooFewRows {
        /// Declared rows.
        n: usize,
    },
    /// Zero columns.
    #[error("data has no features (p = 0)")]
    NoFeatures,
    /// The CPVE threshold is not in `(0, 1]`.
    #[error("CPVE threshold {0} is not in (0, 1]")]
    Threshold(f64),
    /// `max_components` was `Some(0)`.
    #[error("max_components must be at least 1")]
    ZeroMaxComponents,
    /// The data holds a NaN or an infinity.
    #[error("x[{row}][{col}] is not finite")]
    NonFinite {
        /// Row of the first offending value.
        row: usize,
        /// Column of the first offending value.
        col: usize,
    },
    /// All rows are identical, so there are no principal axes.
    #[error("all rows are identical: zero variance")]
    ZeroVariance,
    /// faer's eigendecomposition or SVD did not converge.
    #[error("{0} did not converge")]
    NoConvergence(&'static str),
}

/// Fits PCA by the Gram-matrix route (see the module documentation).
///
/// `x` is the row-major `n x p` data matrix (one window per row). Keeps the smallest `t` with
/// CPVE `>= cpve_threshold` (the paper uses 0.99), then at most `max_components`.
///
/// # Errors
///
/// [`PcaError`] for a wrong shape, fewer than 2 rows, no columns, a threshold outside `(0, 1]`,
/// `max_components == Some(0)`, a non-finite value, identical rows, or (in principle) a
/// non-converging eigensolver.
pub fn fit_pca(
    x: &[f32],
    n: usize,
    p: usize,
    cpve_threshold: f64,
    max_components: Option<usize>,
) -> Result<PcaFit, PcaError> {
    in_fixed_pool(|| fit(x, n, p, cpve_threshold, max_components, Route::Gram))
}

/// Run `f` on a private rayon pool of [`FAER_TASKS`] threads, so that faer sees the same
/// parallelism (and rounds the same way) whatever the caller's pool.
fn in_fixed_pool<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    match rayon::ThreadPoolBuilder::new()
        .num_threads(FAER_TASKS)
        .build()
    {
        Ok(pool) => pool.install(f),
        // No threads to be had: run here (the rounding may then differ, never the validity).
        Err(_) => f(),
    }
}

/// Fits PCA by faer's thin SVD of the centred data: exact reference for [`fit_pca`], same
/// arguments and output conventions.
///
/// # Errors
///
/// As for [`fit_pca`].
pub fn fit_pca_thin_svd(
    x: &[f32],
    n: usize,
    p: usize,
    cpve_threshold: f64,
    max_components: Option<usize>,
) -> Result<PcaFit, PcaError> {
    in_fixed_pool(|| fit(x, n, p, cpve_threshold, max_components, Route::ThinSvd))
}

/// Oversampling of the randomized route's sketch beyond the components it must resolve.
pub const OVERSAMPLE: usize = 16;
/// Power (subspace) iterations of the randomized route (Halko et al.: 1-2 suffice for a
/// decaying spectrum; the test against the exact route checks it).
pub const POWER_ITERATIONS: usize = 2;
/// Columns of the randomized route's first sketch beyond [`OVERSAMPLE`]: enough for the 150-370
/// components the project's window matrices keep at CPVE 0.99-0.999 in one or two rounds,
/// since each doubling starts the sketch again.
pub const FIRST_SKETCH: usize = 256;
/// Rows of the data converted to `f64` and centred at a time by the randomized route.
const BLOCK_ROWS: usize = 2048;

/// Fits PCA by the randomized range finder of Halko, Martinsson and Tropp (2011, algorithms
/// 4.4 and 5.1) with [`POWER_ITERATIONS`] subspace iterations: the route for window matrices
/// too large for the Gram matrix's `n x n` (see the module documentation).
///
/// The data are read in blocks of rows, converted to `f64` and centred on the fly, so the
/// memory beyond `x` is a few `n x l` and `p x l` matrices (`l` = components sought plus
/// [`OVERSAMPLE`]). The sketch starts at `l = FIRST_SKETCH + OVERSAMPLE` columns (or
/// `max_components + OVERSAMPLE`) and doubles until the CPVE threshold is reached among its leading
/// `l - OVERSAMPLE` values or the rank is exhausted. The CPVE denominator is the exact total
/// variance (the squared Frobenius norm of the centred data), so `cpve` is exact up to the
/// sketch's accuracy of each `s_i`; it stops below 1 where the sketch stops. The Gaussian test
/// matrix is drawn from `seed`, so the fit is deterministic like the exact routes.
///
/// # Errors
///
/// As for [`fit_pca`].
pub fn fit_pca_randomized(
    x: &[f32],
    n: usize,
    p: usize,
    cpve_threshold: f64,
    max_components: Option<usize>,
    seed: u64,
) -> Result<PcaFit, PcaError> {
    in_fixed_pool(|| randomized(x, n, p, cpve_threshold, max_components, seed))
}

/// `Xc M` for a `p x l` matrix `M`: the centred data times `M`, `n x l`, block by block.
fn centred_times(x: &[f32], p: usize, mean: &[f64], m: MatRef<'_, f64>, par: Par) -> Mat<f64> {
    let n = x.len() / p;
    let l = m.ncols();
    let mut out = Mat::<f64>::zeros(n, l);
    let mut buf = Vec::with_capacity(BLOCK_ROWS * p);
    for (b, rows) in x.chunks(BLOCK_ROWS * p).enumerate() {
        let nb = rows.len() / p;
        let xb = centred_block(rows, mean, &mut buf);
        matmul(
            out.as_mut().subrows_mut(b * BLOCK_ROWS, nb),
            Accum::Replace,
            MatRef::from_row_major_slice(xb, nb, p),
            m,
            1.0,
            par,
        );
    }
    out
}

/// One block of rows converted to `f64` and centred, in `buf`.
fn centred_block<'a>(rows: &[f32], mean: &[f64], buf: &'a mut Vec<f64>) -> &'a [f64] {
    buf.clear();
    for row in rows.chunks_exact(mean.len()) {
        buf.extend(row.iter().zip(mean).map(|(&v, &m)| f64::from(v) - m));
    }
    buf
}

/// `Xc' Q` for an `n x l` matrix `Q`: `p x l`, block by block in a fixed order.
fn centred_t_times(x: &[f32], p: usize, mean: &[f64], q: MatRef<'_, f64>, par: Par) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(p, q.ncols());
    let mut buf = Vec::with_capacity(BLOCK_ROWS * p);
    for (b, rows) in x.chunks(BLOCK_ROWS * p).enumerate() {
        let nb = rows.len() / p;
        let xb = centred_block(rows, mean, &mut buf);
        matmul(
            out.as_mut(),
            if b == 0 { Accum::Replace } else { Accum::Add },
            MatRef::from_row_major_slice(xb, nb, p).transpose(),
            q.subrows(b * BLOCK_ROWS, nb),
            1.0,
            par,
        );
    }
    out
}

fn orthonormal(m: &Mat<f64>) -> Mat<f64> {
    m.as_ref().qr().compute_thin_Q()
}

fn randomized(
    x: &[f32],
    n: usize,
    p: usize,
    cpve_threshold: f64,
    max_components: Option<usize>,
    seed: u64,
) -> Result<PcaFit, PcaError> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    check(x, n, p, cpve_threshold, max_components)?;
    let start = Instant::now();
    let mean = column_mean(x, n, p)?;
    // Exact total variance, summed block by block in order.
    let total: f64 = x
        .par_chunks(BLOCK_ROWS * p)
        .map(|rows| {
            rows.chunks_exact(p)
                .map(|r| {
                    r.iter()
                        .zip(&mean)
                        .map(|(&v, &m)| (f64::from(v) - m).powi(2))
                        .sum::<f64>()
                })
                .sum::<f64>()
        })
        .collect::<Vec<f64>>()
        .iter()
        .sum();
    if total <= 0.0 {
        return Err(PcaError::ZeroVariance);
    }
    let par = Par::rayon(FAER_TASKS);
    let full = n.min(p);
    let mut l = (max_components.unwrap_or(FIRST_SKETCH) + OVERSAMPLE).min(full);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7263_615f_7063_6121);
    loop {
        let omega = Mat::<f64>::from_fn(p, l, |_, _| StandardNormal.sample(&mut rng));
        let mut q = orthonormal(&centred_times(x, p, &mean, omega.as_ref(), par));
        for _ in 0..POWER_ITERATIONS {
            let z = orthonormal(&centred_t_times(x, p, &mean, q.as_ref(), par));
            q = orthonormal(&centred_times(x, p, &mean, z.as_ref(), par));
        }
        // B' = Xc' Q (p x l) = V S W': the axes are V's columns.
        let bt = centred_t_times(x, p, &mean, q.as_ref(), par);
        let svd = bt
            .as_ref()
            .thin_svd()
            .map_err(|_| PcaError::NoConvergence("thin SVD of the sketch"))?;
        let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
        let s2: Vec<f64> = s.iter().map(|v| v * v).collect();
        let rank_tol = RANK_TOL_FACTOR * n.max(p) as f64 * f64::EPSILON;
        let r = nonzero_count(&s2, rank_tol);
        if r == 0 {
            return Err(PcaError::ZeroVariance);
        }
        let cp: Vec<f64> = s2[..r]
            .iter()
            .scan(0.0, |acc, v| {
                *acc += v;
                Some(*acc / total)
            })
            .collect();
        // A sketch of every column is exact: all its values count.
        let resolved = if l == full {
            r
        } else {
            r.min(l - OVERSAMPLE).max(1)
        };
        let t = cp[..resolved]
            .iter()
            .position(|&v| v >= cpve_threshold)
            .map(|i| i + 1);
        let capped = max_components.is_some_and(|m| m <= resolved);
        tracing::debug!(elapsed = ?start.elapsed(), l, ?t, "pca: randomized sketch");
        if t.is_some() || capped || l == full || r < l {
            let t = t
                .unwrap_or(resolved)
                .min(max_components.unwrap_or(usize::MAX))
                .min(r);
            let mut components = Vec::with_capacity(t * p);
            for k in 0..t {
                let mut axis: Vec<f64> = svd.U().col(k).iter().copied().collect();
                fix_sign(&mut axis);
                components.extend(axis.iter().map(|&v| v as f32));
            }
            return Ok(PcaFit {
                mean: mean.iter().map(|&m| m as f32).collect(),
                components,
                singular_values: s[..r].to_vec(),
                cpve: cp,
                n_components: t,
            });
        }
        l = (2 * l).min(full);
    }
}

/// The argument checks every route shares.
fn check(
    x: &[f32],
    n: usize,
    p: usize,
    cpve_threshold: f64,
    max_components: Option<usize>,
) -> Result<(), PcaError> {
    if n < 2 {
        return Err(PcaError::TooFewRows { n });
    }
    if p == 0 {
        return Err(PcaError::NoFeatures);
    }
    if n.checked_mul(p) != Some(x.len()) {
        return Err(PcaError::Shape { len: x.len(), n, p });
    }
    if !(cpve_threshold > 0.0 && cpve_threshold <= 1.0) {
        return Err(PcaError::Threshold(cpve_threshold));
    }
    if max_components == Some(0) {
        return Err(PcaError::ZeroMaxComponents);
    }
    Ok(())
}

#[derive(Clone, Copy, Debug)]
enum Route {
    Gram,
    ThinSvd,
}

fn fit(
    x: &[f32],
    n: usize,
    p: usize,
    cpve_threshold: f64,
    max_components: Option<usize>,
    route: Route,
) -> Result<PcaFit, PcaError> {
    check(x, n, p, cpve_threshold, max_components)?;
    let start = Instant::now();
    let mean = column_mean(x, n, p)?;
    // Xc' as a column-major p x n matrix: column i is centred window i, contiguous.
    let mut yt = vec![0.0f64; n * p];
    yt.par_chunks_mut(p)
        .zip(x.par_chunks(p))
        .for_each(|(y, row)| {
            for ((y, &v), &m) in y.iter_mut().zip(row).zip(&mean) {
                *y = f64::from(v) - m;
            }
        });
    let y = MatRef::from_column_major_slice(&yt, p, n);
    tracing::debug!(elapsed = ?start.elapsed(), "pca: centred");

    // A fixed task count, not the pool's size: faer splits its work by this number, so the
    // rounding (and the basis, bit for bit) does not depend on how many threads run the tasks.
    let par = Par::rayon(FAER_TASKS);
    let rank_tol = RANK_TOL_FACTOR * n.max(p) as f64 * f64::EPSILON;
    let (singular_values, axes) = match route {
        Route::Gram => {
            let mut g = Mat::<f64>::zeros(n, n);
            triangular::matmul(
                g.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Replace,
                y.transpose(),
                BlockStructure::Rectangular,
                y,
                BlockStructure::Rectangular,
                1.0,
                par,
            );
            tracing::debug!(elapsed = ?start.elapsed(), "pca: gram");
            let evd = g
                .as_ref()
                .self_adjoint_eigen(Side::Lower)
                .map_err(|_| PcaError::NoConvergence("symmetric eigendecomposition"))?;
            drop(g);
            tracing::debug!(elapsed = ?start.elapsed(), "pca: eigendecomposition");
            // Eigenvalues come nondecreasing: reverse, clamp rounding below zero.
            let lambda: Vec<f64> = evd
                .S()
                .column_vector()
                .iter()
                .rev()
                .map(|&l| l.max(0.0))
                .collect();
            let r = nonzero_count(&lambda, rank_tol);
            if r == 0 {
                return Err(PcaError::ZeroVariance);
            }
            let sigma: Vec<f64> = lambda[..r].iter().map(|l| l.sqrt()).collect();
            let t = n_kept(&sigma, cpve_threshold, max_components);
            let u = evd.U();
            let ut = Mat::<f64>::from_fn(n, t, |i, k| *u.get(i, n - 1 - k));
            drop(evd);
            let mut a = Mat::<f64>::zeros(p, t);
            matmul(a.as_mut(), Accum::Replace, y, ut.as_ref(), 1.0, par);
            let axes: Vec<Vec<f64>> = (0..t)
                .map(|k| a.col(k).iter().map(|v| v / sigma[k]).collect())
                .collect();
            tracing::debug!(elapsed = ?start.elapsed(), "pca: axes");
            (sigma, axes)
        }
        Route::ThinSvd => {
            let svd = y
                .thin_svd()
                .map_err(|_| PcaError::NoConvergence("thin SVD"))?;
            let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
            let s2: Vec<f64> = s.iter().map(|v| v * v).collect();
            let r = nonzero_count(&s2, rank_tol);
            if r == 0 {
                return Err(PcaError::ZeroVariance);
            }
            let sigma = s[..r].to_vec();
            let t = n_kept(&sigma, cpve_threshold, max_components);
            let axes: Vec<Vec<f64>> = (0..t)
                .map(|k| svd.U().col(k).iter().copied().collect())
                .collect();
            (sigma, axes)
        }
    };
    drop(yt);

    let n_components = axes.len();
    let mut components = Vec::with_capacity(n_components * p);
    for mut axis in axes {
        fix_sign(&mut axis);
        components.extend(axis.iter().map(|&v| v as f32));
    }
    let cpve = cpve(&singular_values);
    tracing::debug!(
        elapsed = ?start.elapsed(),
        n_components,
        rank = singular_values.len(),
        "pca: done"
    );
    Ok(PcaFit {
        mean: mean.iter().map(|&m| m as f32).collect(),
        components,
        singular_values,
        cpve,
        n_components,
    })
}

/// Column mean in `f64`, rows summed in order. Also rejects non-finite values and data whose
/// rows are all identical.
fn column_mean(x: &[f32], n: usize, p: usize) -> Result<Vec<f64>, PcaError> {
    let mut sum = vec![0.0f64; p];
    let first = &x[..p];
    let mut all_same = true;
    for (i, row) in x.chunks_exact(p).enumerate() {
        if let Some(col) = row.iter().position(|v| !v.is_finite()) {
            return Err(PcaError::NonFinite { row: i, col });
        }
        all_same = all_same && row == first;
        for (s, &v) in sum.iter_mut().zip(row) {
            *s += f64::from(v);
        }
    }
    if all_same {
        return Err(PcaError::ZeroVariance);
    }
    let inv = n as f64;
    Ok(sum.into_iter().map(|s| s / inv).collect())
}

/// Number of leading entries of the nonincreasing `s2` (squared singular values) above
/// `tol * s2[0]`.
fn nonzero_count(s2: &[f64], tol: f64) -> usize {
    match s2.first() {
        Some(&top) if top > 0.0 => s2.iter().take_while(|&&v| v > tol * top).count(),
        _ => 0,
    }
}

/// Cumulative proportion of variance explained; the last entry is exactly 1 because the
/// total is summed in the same order as the running sum.
fn cpve(sigma: &[f64]) -> Vec<f64> {
    let total: f64 = sigma.iter().map(|s| s * s).sum();
    let mut acc = 0.0;
    sigma
        .iter()
        .map(|s| {
            acc += s * s;
            acc / total
        })
        .collect()
}

/// The smallest `t` with `cpve(t) >= threshold`, capped by `max_components`.
fn n_kept(sigma: &[f64], threshold: f64, max_components: Option<usize>) -> usize {
    let c = cpve(sigma);
    let t = c
        .iter()
        .position(|&v| v >= threshold)
        .map_or(sigma.len(), |i| i + 1);
    max_components.map_or(t, |m| t.min(m))
}

/// Flips `axis` so that its largest-magnitude entry (the first, on ties) is positive.
fn fix_sign(axis: &mut [f64]) {
    let mut best = 0;
    for (j, v) in axis.iter().enumerate() {
        if v.abs() > axis[best].abs() {
            best = j;
        }
    }
    if axis[best] < 0.0 {
        axis.iter_mut().for_each(|v| *v = -*v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        StandardNormal.sample(rng)
    }

    /// Orthonormal columns (p x r, column-major as Vec of columns) by modified Gram-Schmidt.
    fn random_orthonormal(rng: &mut ChaCha8Rng, p: usize, r: usize) -> Vec<Vec<f64>> {
        let mut q: Vec<Vec<f64>> = Vec::with_capacity(r);
        for _ in 0..r {
            let mut v: Vec<f64> = (0..p).map(|_| gauss(rng)).collect();
            for _ in 0..2 {
                for u in &q {
                    let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
                    v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
                }
            }
            let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
            v.iter_mut().for_each(|a| *a /= norm);
            q.push(v);
        }
        q
    }

    /// `x = mu + L diag(s) Q' + noise`: planted rank `s.len()` structure in an `n x p` matrix.
    fn planted(seed: u64, n: usize, p: usize, s: &[f64], noise: f64) -> (Vec<f32>, Vec<Vec<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let q = random_orthonormal(&mut rng, p, s.len());
        let mu: Vec<f64> = (0..p).map(|_| 5.0 * gauss(&mut rng)).collect();
        let mut x = Vec::with_capacity(n * p);
        for _ in 0..n {
            let l: Vec<f64> = s.iter().map(|sk| sk * gauss(&mut rng)).collect();
            for j in 0..p {
                let signal: f64 = l.iter().zip(&q).map(|(lk, qk)| lk * qk[j]).sum();
                x.push((mu[j] + signal + noise * gauss(&mut rng)) as f32);
            }
        }
        (x, q)
    }

    fn axis(fit: &PcaFit, k: usize) -> &[f32] {
        let p = fit.n_features();
        &fit.components[k * p..(k + 1) * p]
    }

    fn dot(a: &[f32], b: &[f32]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(&x, &y)| f64::from(x) * f64::from(y))
            .sum()
    }

    #[test]
    fn pca_recovers_planted_low_rank_structure() {
        let (n, p) = (300, 2000);
        let s = [100.0, 70.0, 50.0, 35.0, 25.0];
        let (x, q) = planted(1, n, p, &s, 0.05);
        let fit = fit_pca(&x, n, p, 0.99, None).unwrap();
        assert_eq!(fit.n_components, 5, "cpve = {:?}", &fit.cpve[..8]);
        assert!(fit.cpve[3] < 0.99 && fit.cpve[4] >= 0.99);
        // Cosines of the principal angles between span(Q) and the fitted span: singular values
        // of the 5 x 5 matrix Q' A'.
        let m = Mat::<f64>::from_fn(5, 5, |i, k| {
            q[i].iter()
                .zip(axis(&fit, k))
                .map(|(a, &b)| a * f64::from(b))
                .sum()
        });
        let cosines = m.as_ref().singular_values().unwrap();
        let min_cos = cosines.iter().copied().fold(f64::INFINITY, f64::min);
        let max_sin = (1.0 - min_cos * min_cos).max(0.0).sqrt();
        assert!(max_sin < 0.02, "largest principal angle sine {max_sin}");
        // Orthonormal, unit-length, sign convention.
        for k in 0..5 {
            for l in 0..5 {
                let d = dot(axis(&fit, k), axis(&fit, l));
                let want = if k == l { 1.0 } else { 0.0 };
                assert!((d - want).abs() < 1e-5, "<a{k}, a{l}> = {d}");
            }
            let a = axis(&fit, k);
            let big = a.iter().copied().fold(0.0f32, |m, v| m.max(v.abs()));
            let first = a.iter().position(|v| v.abs() == big).unwrap();
            assert!(a[first] > 0.0);
        }
        // The mean is recovered and the CPVE curve is monotone ending at 1.
        assert_eq!(fit.mean.len(), p);
        assert!(fit.cpve.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(*fit.cpve.last().unwrap(), 1.0);
        assert_eq!(fit.singular_values.len(), fit.cpve.len());
        assert!(fit.singular_values.len() < n);
    }

    #[test]
    fn pca_gram_route_matches_thin_svd() {
        let (n, p) = (120, 700);
        let s: Vec<f64> = (0..12).map(|k| 50.0 * 0.7f64.powi(k)).collect();
        let (x, _) = planted(2, n, p, &s, 0.01);
        let gram = fit_pca(&x, n, p, 1.0, Some(12)).unwrap();
        let svd = fit_pca_thin_svd(&x, n, p, 1.0, Some(12)).unwrap();
        assert_eq!(gram.singular_values.len(), svd.singular_values.len());
        assert_eq!(gram.singular_values.len(), n - 1);
        for (i, (a, b)) in gram
            .singular_values
            .iter()
            .zip(&svd.singular_values)
            .enumerate()
        {
            assert!((a - b).abs() <= 1e-6 * b, "sigma_{i}: gram {a} svd {b}");
        }
        assert_eq!(gram.n_components, 12);
        assert_eq!(svd.n_components, 12);
        for k in 0..12 {
            let (a, b) = (axis(&gram, k), axis(&svd, k));
            let sign = dot(a, b).signum() as f32;
            let diff = a
                .iter()
                .zip(b)
                .map(|(&u, &v)| (u - sign * v).abs())
                .fold(0.0f32, f32::max);
            assert!(diff < 1e-5, "axis {k}: max difference {diff}");
        }
        assert_eq!(gram.mean, svd.mean);
        for (a, b) in gram.cpve.iter().zip(&svd.cpve) {
            assert!((a - b).abs() < 1e-9);
        }
    }

    #[test]
    fn randomized_route_matches_the_exact_one_on_the_leading_components() {
        // More rows than one block, so the blocked products are exercised.
        let (n, p) = (2600, 300);
        let s: Vec<f64> = (0..20).map(|k| 50.0 * 0.8f64.powi(k)).collect();
        let (x, _) = planted(4, n, p, &s, 0.05);
        let exact = fit_pca(&x, n, p, 0.99, None).unwrap();
        let rnd = fit_pca_randomized(&x, n, p, 0.99, None, 1).unwrap();
        assert_eq!(rnd.n_components, exact.n_components);
        assert_eq!(rnd.mean, exact.mean);
        for k in 0..rnd.n_components {
            let (a, b) = (exact.singular_values[k], rnd.singular_values[k]);
            assert!(
                (a - b).abs() <= 1e-6 * a,
                "sigma_{k}: exact {a} randomized {b}"
            );
            assert!((exact.cpve[k] - rnd.cpve[k]).abs() < 1e-9, "cpve_{k}");
            let d = dot(axis(&exact, k), axis(&rnd, k));
            assert!(d > 0.9999, "axis {k}: cosine {d}");
        }
        // Seeded: the same seed gives the same bits, another the same fit to rounding.
        assert_eq!(rnd, fit_pca_randomized(&x, n, p, 0.99, None, 1).unwrap());
        let other = fit_pca_randomized(&x, n, p, 0.99, None, 2).unwrap();
        assert_eq!(other.n_components, rnd.n_components);
        // A threshold beyond the first sketch's resolved values makes it grow.
        let wide: Vec<f64> = (0..400).map(|k| 10.0 * 0.996f64.powi(k)).collect();
        let (x, _) = planted(5, 900, 500, &wide, 0.01);
        let exact = fit_pca(&x, 900, 500, 0.95, None).unwrap();
        let rnd = fit_pca_randomized(&x, 900, 500, 0.95, None, 1).unwrap();
        assert!(exact.n_components > FIRST_SKETCH, "{}", exact.n_components);
        assert_eq!(rnd.n_components, exact.n_components);
        assert_eq!(
            fit_pca_randomized(&x, 3, 500, 0.95, None, 1),
            Err(PcaError::Shape {
                len: 450_000,
                n: 3,
                p: 500
            })
        );
    }

    #[test]
    fn pca_fit_is_deterministic() {
        let (n, p) = (300, 2000);
        let (x, _) = planted(3, n, p, &[40.0, 30.0, 20.0, 10.0], 0.5);
        let a = fit_pca(&x, n, p, 0.99, None).unwrap();
        let b = fit_pca(&x, n, p, 0.99, None).unwrap();
        let bits32 = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let bits64 = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits32(&a.components), bits32(&b.components));
        assert_eq!(bits32(&a.mean), bits32(&b.mean));
        assert_eq!(bits64(&a.singular_values), bits64(&b.singular_values));
        assert_eq!(bits64(&a.cpve), bits64(&b.cpve));
        assert_eq!(a.n_components, b.n_components);
        assert_eq!(a.to_projection().unwrap(), b.to_projection().unwrap());
    }

    #[test]
    fn pca_max_components_caps_t() {
        let (n, p) = (60, 200);
        let (x, _) = planted(4, n, p, &[10.0, 8.0, 6.0, 4.0, 2.0], 0.01);
        assert_eq!(fit_pca(&x, n, p, 0.99, None).unwrap().n_components, 5);
        let capped = fit_pca(&x, n, p, 0.99, Some(3)).unwrap();
        assert_eq!(capped.n_components, 3);
        assert_eq!(capped.components.len(), 3 * p);
        assert_eq!(capped.to_projection().unwrap().n_components(), 3);
        // A tiny threshold keeps one component.
        assert_eq!(fit_pca(&x, n, p, 1e-9, None).unwrap().n_components, 1);
    }

    #[test]
    fn pca_rejects_bad_input() {
        let x = vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 7.0];
        assert_eq!(
            fit_pca(&x, 2, 4, 0.99, None),
            Err(PcaError::Shape { len: 6, n: 2, p: 4 })
        );
        assert_eq!(
            fit_pca(&x[..3], 1, 3, 0.99, None),
            Err(PcaError::TooFewRows { n: 1 })
        );
        assert_eq!(fit_pca(&[], 2, 0, 0.99, None), Err(PcaError::NoFeatures));
        assert_eq!(fit_pca(&x, 2, 3, 0.0, None), Err(PcaError::Threshold(0.0)));
        assert_eq!(fit_pca(&x, 2, 3, 1.5, None), Err(PcaError::Threshold(1.5)));
        assert!(matches!(
            fit_pca(&x, 2, 3, f64::NAN, None),
            Err(PcaError::Threshold(_))
        ));
        assert_eq!(
            fit_pca(&x, 2, 3, 0.99, Some(0)),
            Err(PcaError::ZeroMaxComponents)
        );
        let mut bad = x.clone();
        bad[4] = f32::NAN;
        assert_eq!(
            fit_pca(&bad, 2, 3, 0.99, None),
            Err(PcaError::NonFinite { row: 1, col: 1 })
        );
        let same = [0.1f32, 2.5, -3.0, 0.1, 2.5, -3.0, 0.1, 2.5, -3.0];
        assert_eq!(
            fit_pca(&same, 3, 3, 0.99, None),
            Err(PcaError::ZeroVariance)
        );
        assert_eq!(
            fit_pca_thin_svd(&same, 3, 3, 0.99, None),
            Err(PcaError::ZeroVariance)
        );
        // Two distinct rows: exactly one axis, along their difference.
        let fit = fit_pca(&x, 2, 3, 0.99, None).unwrap();
        assert_eq!(fit.singular_values.len(), 1);
        assert_eq!(fit.n_components, 1);
        let want = [3.0f32, 3.0, 4.0].map(|v| v / 34.0f32.sqrt());
        for (a, w) in fit.components.iter().zip(want) {
            assert!((a - w).abs() < 1e-6);
        }
    }
}

//! The PCA projection applied to every window on the tick path.
//!
//! A [`Projection`] holds the column mean `m` (length `p`) and the first `t` principal axes as a
//! row-major `t x p` basis `B`, and maps a feature window `x` (length `p`) to its `t` principal
//! component scores
//!
//! ```text
//! out_k = sum_j B[k][j] * (x_j - m_j)        k = 0 .. t
//! ```
//!
//! # Fast path
//!
//! [`Projection::project`] allocates nothing and streams `x` once per group of
//! [`ROWS_PER_PASS`] basis rows (twice as many in the AVX-512 loop, below), with `[f32; LANES]`
//! accumulators per row that the compiler turns into SIMD lanes on any target (portable code, no
//! intrinsics; the intrinsics in this module are the `f16` widening and the AVX-512 loop below).
//! On x86-64 the same loop is also compiled for AVX2 and chosen at
//! run time when the CPU has it: a multiply and an add per term in both, never fused, so both
//! give the same bits. At `p = 13013` the work is `t * p`
//! multiply-adds, about 0.46 M for the paper's `t = 35`: roughly 40 us per call at `t = 35` and
//! 140 us at `t = 80` on the baseline x86-64 target (SSE2), against a 50 ms tick. The shipped
//! model's 40 x 4576 basis takes about 10 us with AVX2 (`cargo bench --bench tick`), about what
//! streaming its 0.7 MB from L2 costs; rounded to `f16` (below), 8 us. The basis is stored in
//! 32-byte aligned blocks (`Lanes`), so when `p` is a multiple of [`LANES`] (the shipped
//! models' 4576) no 8-lane load of it straddles two cache lines; from a plain `Vec<f32>`, which
//! the allocator placed 16 bytes past a page boundary, the same projection took 10.0 us instead
//! of 8.5. (Only the first row is aligned when `p` is not a multiple of `LANES`.)
//!
//! # Half-precision basis
//!
//! A basis whose every value is exactly an IEEE half-precision (`f16`) number, as training
//! leaves it when asked to ([`Projection::rounded_to_f16`], `train --basis-precision f16`), is
//! recognised at construction ([`Projection::is_half_precision`]). On a CPU with AVX2 and F16C
//! it is also kept packed as `f16` bits (16-byte loads, which the allocator's 16-byte alignment
//! keeps within cache lines when `p` is a multiple of [`LANES`]; in pairs of rows with AVX-512,
//! below), and the tick streams that half-size copy, widening each value to
//! `f32` as it is loaded; elsewhere no copy is made and the tick reads the `f32` values. Widening an
//! `f16` to `f32` is exact, so the arithmetic is the `f32` loop's on the same values: the same
//! bits as the portable loop over the `f32` copy (test
//! `pca_f16c_and_portable_paths_give_the_same_bits`), on any CPU. The model file is unchanged
//! (it stores the `f32` values); whether a basis is half precision is read off its values. The
//! forest of such a model is grown on the scores of the rounded basis, so rounding costs the
//! model nothing it was not trained with.
//!
//! # AVX-512
//!
//! On a CPU with AVX-512F and VBMI2 (Ice Lake and later, Zen 4 and later: those that keep
//! their clock for 512-bit arithmetic; `can_stream_pairs`) the packed copy holds the rows in
//! pairs instead (`pair_rows`): the same [`LANES`] features of two rows side by side on a
//! 32-byte boundary, 16 values that one `vcvtph2ps` widens into a 512-bit register, multiplied
//! by the window's 8 values repeated in both halves. One multiply and one add then do two rows'
//! terms, where the 8-lane loop does one. Each lane's sum is still the 8-lane loop's, in the same
//! order, flushed the same way, so the scores are the same bits (test
//! `pca_f16c_and_portable_paths_give_the_same_bits`), and a model's card reproduces on any CPU.
//! For the flight model's 219 x 1366 basis on this project's Zen 5 virtual machine it took a
//! quarter or more off the projection (`cargo bench --bench tick -- flight/projection`: the
//! `f16_rows` and `f16_pairs` lines).
//!
//! # Mean folded into a bias
//!
//! At construction the mean is folded into a per-component bias `bias_k = sum_j B[k][j] m_j`
//! (accumulated in `f64`), so the tick computes `out_k = dot(B_k, x) - bias_k` and never reads
//! the mean. Numerical consequence: the `f32` dot product runs over the raw feature values, not
//! over the deviations `x - m`, so its rounding error scales with the raw magnitudes
//! `sum_j |B[k][j] x_j|` (altitude in thousands of feet, heading in hundreds of degrees) and not
//! with the score. When `|x|` is much larger than `|x - m|` the two large terms cancel, so the
//! absolute error of every score is set by the raw magnitudes and a small score has a large
//! relative error. To keep that error small, no `f32` running sum is longer than
//! [`BLOCK_CHUNKS`] terms: the lanes are flushed into `f64` totals every block, and the bias is
//! subtracted in `f64`. On windows with the real channels' magnitudes (test
//! `pca_fast_projection_matches_f64_formula_on_realistic_magnitudes`, `t = 35`) the error against
//! the `f64` formula is about 2e-6 of the window's largest score and below 1e-3 of each
//! component's spread over the training windows. Without the block flush it was 2e-4 and 8e-3;
//! centring in `f32` inside the loop instead of folding gave 8e-6 and 2e-3.
//!
//! # Loading
//!
//! A `Projection` can only exist in a consistent state: [`Projection::new`] and deserialisation
//! both run [`Projection::validate`], so a corrupted model file yields a [`ProjectionError`]
//! instead of a panic later on the tick path. The serialised form holds `mean`, `basis`,
//! `n_components` and `n_features`; the bias is recomputed on load.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Width of the per-row accumulators (f32 lanes) in [`Projection::project`].
pub const LANES: usize = 8;

/// Number of basis rows accumulated in one pass over the input window.
pub const ROWS_PER_PASS: usize = 8;

/// Number of `LANES`-wide chunks summed in `f32` before the partial sums are flushed into `f64`
/// (bounds the length of every `f32` running sum to this many terms per lane).
pub const BLOCK_CHUNKS: usize = 64;

/// Why a [`Projection`] (or one call of [`Projection::try_project`]) was rejected.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ProjectionError {
    /// The projection has no input features.
    #[error("projection has no features (n_features = 0)")]
    NoFeatures,
    /// The projection has no output components.
    #[error("projection has no components (n_components = 0)")]
    NoComponents,
    /// `n_components * n_features` does not fit in `usize`.
    #[error("basis size {n_components} x {n_features} overflows usize")]
    SizeOverflow {
        /// Declared number of components.
        n_components: usize,
        /// Declared number of features.
        n_features: usize,
    },
    /// A vector does not have the length the declared shape implies.
    #[error("{what} has length {actual}, expected {expected}")]
    Length {
        /// Which vector (`"mean"`, `"basis"`, `"bias"`, `"input"`, `"output"`).
        what: &'static str,
        /// Length implied by `n_components` and `n_features`.
        expected: usize,
        /// Length found.
        actual: usize,
    },
    /// A value of the basis's padding after its last row is not zero (only a bug can do this).
    #[error("basis padding value {index} is not zero")]
    Padding {
        /// Index of the first nonzero padding value, counted from the start of the basis.
        index: usize,
    },
    /// A stored value is NaN or infinite.
    #[error("{what}[{index}] is not finite")]
    NonFinite {
        /// Which vector (`"mean"` or `"basis"`).
        what: &'static str,
        /// Index of the first offending entry.
        index: usize,
    },
}

/// A fitted PCA projection: column mean plus the first `n_components` principal axes.
///
/// Fields are private so that a value always satisfies [`Projection::validate`]; use
/// [`Projection::new`] or deserialisation to build one.
#[derive(Debug, Clone, Deserialize)]
#[serde(try_from = "ProjectionRepr")]
pub struct Projection {
    /// Column mean of the training windows, length `n_features`.
    mean: Vec<f32>,
    /// Principal axes, `n_components x n_features`, row-major (row `k` is axis `k`), on
    /// 32-byte boundaries and padded with zeros to whole [`Lanes`]; serialised as the
    /// `n_components x n_features` values alone ([`ProjectionRef`]).
    basis: Vec<Lanes>,
    /// Number of principal components `t`.
    n_components: usize,
    /// Number of input features `p`.
    n_features: usize,
    /// `bias[k] = sum_j basis[k][j] * mean[j]`, derived from the fields above.
    bias: Vec<f64>,
    /// Every basis value is exactly an `f16`; derived from `basis`.
    half_exact: bool,
    /// The basis as `f16` bits, when `half_exact` and this CPU can stream them (AVX2 and F16C,
    /// or AVX-512); derived from `basis` (see the module documentation, "Half-precision
    /// basis" and "AVX-512").
    half: Option<HalfCopy>,
}

/// How [`Projection::project`] reads the basis ([`Projection::streaming`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Streaming {
    /// The `f32` values.
    F32,
    /// The `f16` copy row by row, with AVX2 and F16C.
    F16Rows,
    /// The `f16` copy two rows at a time, with AVX-512.
    F16Pairs,
}

/// The packed `f16` copy of a half-precision basis that [`Projection::project`] streams.
#[derive(Debug, Clone)]
enum HalfCopy {
    /// Row by row, as the basis ([`Projection::project_f16c`]).
    Rows(Vec<u16>),
    /// Rows in pairs, a chunk of each at a time ([`pair_rows`], [`Projection::project_avx512`]).
    Pairs(Vec<PairChunk>),
}

/// The same [`LANES`] features of two basis rows as `f16` bits, on a 32-byte boundary so that
/// no load of one straddles two cache lines ([`pair_rows`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(C, align(32))]
struct PairChunk([u16; 2 * LANES]);

impl HalfCopy {
    /// The copy this CPU streams fastest of a basis of `n_components` rows of `n_features`
    /// whose values are the `f16` bits `bits`, if it can stream one.
    fn for_this_cpu(bits: Vec<u16>, n_components: usize, n_features: usize) -> Option<HalfCopy> {
        if can_stream_pairs() {
            Some(HalfCopy::Pairs(pair_rows(&bits, n_components, n_features)))
        } else if can_stream_f16() {
            Some(HalfCopy::Rows(bits))
        } else {
            None
        }
    }

    /// Its length in `f16` values for a basis of `n_components` rows of `n_features`.
    fn expected_len(&self, n_components: usize, n_features: usize) -> usize {
        match self {
            HalfCopy::Rows(_) => n_components * n_features,
            HalfCopy::Pairs(_) => n_components.div_ceil(2) * (n_features / LANES) * 2 * LANES,
        }
    }

    /// Its length in `f16` values.
    fn len(&self) -> usize {
        match self {
            HalfCopy::Rows(v) => v.len(),
            HalfCopy::Pairs(v) => v.len() * 2 * LANES,
        }
    }
}

/// The `f16` bits of a basis of `n_components` rows of `n_features` (`bits`, row-major) laid out
/// for [`Projection::project_avx512`]: for each pair of rows `2i` and `2i + 1`, and each of the
/// `n_features / LANES` whole chunks of [`LANES`] values, that chunk of row `2i` then the same
/// chunk of row `2i + 1`: 16 values, one 512-bit register once widened. A last row without a
/// pair is paired with zeros. The ragged tail of each row (fewer than `LANES` values) is not
/// here: the loop reads it from the `f32` basis.
fn pair_rows(bits: &[u16], n_components: usize, n_features: usize) -> Vec<PairChunk> {
    let n = n_features / LANES;
    let mut out = vec![PairChunk::default(); n_components.div_ceil(2) * n];
    for (r, row) in bits.chunks_exact(n_features).enumerate() {
        let (pair, half) = (r / 2, r % 2);
        for (c, chunk) in row[..n * LANES].chunks_exact(LANES).enumerate() {
            out[pair * n + c].0[half * LANES..(half + 1) * LANES].copy_from_slice(chunk);
        }
    }
    out
}

/// Equal when the stored fields are: the mean, the basis values (not the padding),
/// `n_components` and `n_features`, compared as `f32` values (so `-0.0 == 0.0`, as for the
/// serialised vectors). The derived fields follow from these.
impl PartialEq for Projection {
    fn eq(&self, other: &Self) -> bool {
        self.n_components == other.n_components
            && self.n_features == other.n_features
            && self.mean == other.mean
            && self.basis() == other.basis()
    }
}

/// [`LANES`] consecutive basis values on a 32-byte boundary. A basis stored as these starts
/// on such a boundary, and so does every row when `n_features` is a multiple of `LANES` (the
/// shipped models' 4576): no AVX2 load of the basis then straddles two cache lines. (A plain
/// `Vec<f32>` of the basis's size comes from `mmap` 16 bytes past a page boundary, and the
/// projection took 10.0 us instead of 8.5.)
#[derive(Debug, Clone, Copy, PartialEq, Default, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(32))]
struct Lanes([f32; LANES]);

/// `values` stored as [`Lanes`], the last one padded with zeros.
fn pack(values: &[f32]) -> Vec<Lanes> {
    let mut packed = vec![Lanes::default(); values.len().div_ceil(LANES)];
    bytemuck::cast_slice_mut::<Lanes, f32>(&mut packed)[..values.len()].copy_from_slice(values);
    packed
}

/// The serialised form of a [`Projection`], as written: the stored fields in this order, the
/// basis as a plain sequence of its `n_components x n_features` values (no padding).
#[derive(Serialize)]
#[serde(rename = "Projection")]
struct ProjectionRef<'a> {
    mean: &'a [f32],
    basis: &'a [f32],
    n_components: usize,
    n_features: usize,
}

impl Serialize for Projection {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        ProjectionRef {
            mean: &self.mean,
            basis: self.basis(),
            n_components: self.n_components,
            n_features: self.n_features,
        }
        .serialize(s)
    }
}

/// The serialised form of a [`Projection`], as read ([`ProjectionRef`]'s fields, owned).
#[derive(Deserialize)]
struct ProjectionRepr {
    mean: Vec<f32>,
    basis: Vec<f32>,
    n_components: usize,
    n_features: usize,
}

impl TryFrom<ProjectionRepr> for Projection {
    type Error = ProjectionError;

    fn try_from(r: ProjectionRepr) -> Result<Self, Self::Error> {
        Projection::new(r.mean, r.basis, r.n_components, r.n_features)
    }
}

impl Projection {
    /// Builds a projection from the mean (length `n_features`) and a row-major
    /// `n_components x n_features` basis, checking the shape and finiteness
    /// (see [`Projection::validate`]) and folding the mean into the bias.
    ///
    /// # Errors
    ///
    /// The first inconsistency found, as for [`Projection::validate`].
    pub fn new(
        mean: Vec<f32>,
        basis: Vec<f32>,
        n_components: usize,
        n_features: usize,
    ) -> Result<Self, ProjectionError> {
        check_shape(&mean, &basis, n_components, n_features)?;
        let bias = basis
            .chunks_exact(n_features)
            .map(|row| {
                row.iter()
                    .zip(&mean)
                    .map(|(&b, &m)| f64::from(b) * f64::from(m))
                    .sum()
            })
            .collect();
        let half: Option<Vec<u16>> = basis
            .iter()
            .map(|&b| {
                let h = half::f16::from_f32(b);
                (h.to_f32().to_bits() == b.to_bits()).then_some(h.to_bits())
            })
            .collect();
        let half_exact = half.is_some();
        let projection = Projection {
            mean,
            basis: pack(&basis),
            n_components,
            n_features,
            bias,
            half_exact,
            half: half.and_then(|h| HalfCopy::for_this_cpu(h, n_components, n_features)),
        };
        projection.validate()?;
        Ok(projection)
    }

    /// Checks that the lengths agree with `n_components` and `n_features`, that both are
    /// nonzero, and that the mean and basis are finite.
    ///
    /// # Errors
    ///
    /// [`ProjectionError::NoFeatures`], [`ProjectionError::NoComponents`],
    /// [`ProjectionError::SizeOverflow`], [`ProjectionError::Length`] or
    /// [`ProjectionError::NonFinite`], for the first problem found.
    pub fn validate(&self) -> Result<(), ProjectionError> {
        // The stored blocks first: `basis()` slices them by the shape.
        let values = size(self.n_components, self.n_features)?;
        let stored: &[f32] = bytemuck::cast_slice(&self.basis);
        if self.basis.len() != values.div_ceil(LANES) {
            return Err(ProjectionError::Length {
                what: "basis",
                expected: values,
                actual: stored.len(),
            });
        }
        if let Some(i) = stored[values..].iter().position(|v| v.to_bits() != 0) {
            return Err(ProjectionError::Padding { index: values + i });
        }
        check_shape(&self.mean, self.basis(), self.n_components, self.n_features)?;
        if let Some(half) = &self.half {
            let expected = half.expected_len(self.n_components, self.n_features);
            if half.len() != expected {
                return Err(ProjectionError::Length {
                    what: "half-precision basis",
                    expected,
                    actual: half.len(),
                });
            }
        }
        if self.bias.len() != self.n_components {
            return Err(ProjectionError::Length {
                what: "bias",
                expected: self.n_components,
                actual: self.bias.len(),
            });
        }
        Ok(())
    }

    /// Number of principal components `t` (length of the output of [`Projection::project`]).
    pub fn n_components(&self) -> usize {
        self.n_components
    }

    /// Number of input features `p` (length of a window given to [`Projection::project`]).
    pub fn n_features(&self) -> usize {
        self.n_features
    }

    /// Column mean subtracted before projecting, length `n_features`.
    pub fn mean(&self) -> &[f32] {
        &self.mean
    }

    /// Principal axes, row-major `n_components x n_features`.
    pub fn basis(&self) -> &[f32] {
        let values: &[f32] = bytemuck::cast_slice(&self.basis);
        // The padding after the last row is not part of the basis. (`validate` checks the
        // shape against the values; a `Projection` always passed it.)
        &values[..self.n_components * self.n_features]
    }

    /// Whether every basis value is exactly an `f16`, so the tick can stream the half-size
    /// copy (see the module documentation).
    pub fn is_half_precision(&self) -> bool {
        self.half_exact
    }

    /// `"f16"` for a half-precision basis ([`Projection::is_half_precision`]), else `"f32"`:
    /// the name the model card, `validate` and `bench` print.
    pub fn precision_name(&self) -> &'static str {
        if self.is_half_precision() {
            "f16"
        } else {
            "f32"
        }
    }

    /// This projection with every basis value rounded to the nearest `f16` (ties to even) and
    /// the bias recomputed: a half-precision basis. Idempotent.
    ///
    /// # Errors
    ///
    /// [`ProjectionError::NonFinite`] (`"basis"`) if a value rounds to an infinite `f16`
    /// (|b| >= 65520; up to that it rounds to the largest, 65504), which no unit-length
    /// principal axis does.
    pub fn rounded_to_f16(&self) -> Result<Projection, ProjectionError> {
        let basis = self
            .basis()
            .iter()
            .map(|&b| half::f16::from_f32(b).to_f32())
            .collect();
        Projection::new(self.mean.clone(), basis, self.n_components, self.n_features)
    }

    /// Principal axis `k` (length `n_features`).
    ///
    /// # Panics
    ///
    /// If `k >= n_components`.
    pub fn axis(&self, k: usize) -> &[f32] {
        &self.basis()[k * self.n_features..(k + 1) * self.n_features]
    }

    /// Writes the `n_components` scores of window `x` into `out`:
    /// `out[k] = sum_j basis[k][j] * (x[j] - mean[j])`, computed as `dot(basis_k, x) - bias_k`.
    ///
    /// Allocates nothing. See the module documentation for the numerical consequence of the
    /// folded mean.
    ///
    /// # Panics
    ///
    /// If `x.len() != n_features` or `out.len() != n_components`; use
    /// [`Projection::try_project`] to get an error instead.
    pub fn project(&self, x: &[f32], out: &mut [f32]) {
        assert_eq!(x.len(), self.n_features, "input window length");
        assert_eq!(out.len(), self.n_components, "output length");
        #[cfg(target_arch = "x86_64")]
        match &self.half {
            Some(HalfCopy::Pairs(pairs)) if can_stream_pairs() => {
                // SAFETY: `project_avx512` only needs AVX-512F, which the CPU has
                // (`can_stream_pairs`, just above).
                #[allow(unsafe_code)]
                unsafe {
                    self.project_avx512(pairs, x, out)
                };
                return;
            }
            Some(HalfCopy::Rows(half)) if can_stream_f16() => {
                // SAFETY: `project_f16c` only needs AVX2 and F16C, which the CPU has
                // (`can_stream_f16`, just above).
                #[allow(unsafe_code)]
                unsafe {
                    self.project_f16c(half, x, out)
                };
                return;
            }
            _ => {}
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: `project_avx2` only needs AVX2, which the CPU has (checked just above).
            #[allow(unsafe_code)]
            unsafe {
                self.project_avx2(x, out)
            };
            return;
        }
        self.project_portable(x, out);
    }

    /// [`Projection::project`]'s loop compiled for AVX2: 8-lane registers instead of two 4-lane
    /// SSE2 ones. The arithmetic is the portable loop's, operation for operation (a multiply and
    /// an add per term, never fused), so the scores are the same bits on every x86-64 CPU and
    /// in training and on board (test `pca_avx2_and_portable_paths_give_the_same_bits`).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn project_avx2(&self, x: &[f32], out: &mut [f32]) {
        self.project_portable(x, out);
    }

    /// The projection loop for the target the crate was compiled for (SSE2 on baseline
    /// x86-64, NEON on aarch64). Lengths were checked by the caller.
    #[inline(always)]
    fn project_portable(&self, x: &[f32], out: &mut [f32]) {
        self.project_rows(self.basis(), x, out, |c| *c, |b| b);
    }

    /// [`Projection::project`]'s loop over the `f16` copy of the basis, for AVX2 and F16C:
    /// each 8-value chunk is widened to `f32` with one `vcvtph2ps` as it is loaded, and the
    /// rest is the portable loop's arithmetic on the same (exactly widened) values, so the
    /// same bits (test `pca_f16c_and_portable_paths_give_the_same_bits`).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,f16c")]
    fn project_f16c(&self, half: &[u16], x: &[f32], out: &mut [f32]) {
        self.project_rows(
            half,
            x,
            out,
            |c| widen_f16x8(c),
            |h| half::f16::from_bits(h).to_f32(),
        );
    }

    /// [`Projection::project`]'s loop over the paired `f16` copy ([`pair_rows`]), for AVX-512:
    /// each 16-value chunk (the same 8 features of two rows) is widened to `f32` with one
    /// `vcvtph2ps` and multiplied by the window's 8 values repeated, so one 512-bit multiply
    /// and one add do two rows' terms. Each lane's running sum, its flush into `f64` every
    /// [`BLOCK_CHUNKS`] chunks (lanes 0-7 into one row's total, 8-15 into the other's, each in
    /// lane order), the ragged tail and the bias are the portable loop's, operation for
    /// operation, so the same bits (test `pca_f16c_and_portable_paths_give_the_same_bits`).
    /// [`ROWS_PER_PASS`] pairs share a pass over the window.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn project_avx512(&self, pairs: &[PairChunk], x: &[f32], out: &mut [f32]) {
        let n_pairs = self.n_components.div_ceil(2);
        let mut first = 0;
        while first < n_pairs {
            first += match n_pairs - first {
                left if left >= ROWS_PER_PASS => {
                    self.pairs_avx512::<ROWS_PER_PASS>(pairs, first, x, out)
                }
                left if left >= 4 => self.pairs_avx512::<4>(pairs, first, x, out),
                left if left >= 2 => self.pairs_avx512::<2>(pairs, first, x, out),
                _ => self.pairs_avx512::<1>(pairs, first, x, out),
            };
        }
    }

    /// The `P` pairs of rows from pair `first` of [`Projection::project_avx512`], in one pass
    /// over `x`, written to `out`; returns `P`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn pairs_avx512<const P: usize>(
        &self,
        pairs: &[PairChunk],
        first: usize,
        x: &[f32],
        out: &mut [f32],
    ) -> usize {
        use std::arch::x86_64::{
            __m256i, __m512, _mm256_loadu_pd, _mm256_loadu_si256, _mm512_add_ps,
            _mm512_broadcast_f64x4, _mm512_castpd_ps, _mm512_cvtph_ps, _mm512_mul_ps,
            _mm512_setzero_ps,
        };
        let p = self.n_features;
        let (xc, xt) = x.as_chunks::<LANES>();
        let n = xc.len();
        let rows: [&[PairChunk]; P] =
            std::array::from_fn(|k| &pairs[(first + k) * n..(first + k + 1) * n]);
        let mut total = [[0.0f64; 2]; P];
        for (blk, xb) in xc.chunks(BLOCK_CHUNKS).enumerate() {
            let start = blk * BLOCK_CHUNKS;
            let bb: [&[PairChunk]; P] = rows.map(|r| &r[start..start + xb.len()]);
            let mut acc: [__m512; P] = [_mm512_setzero_ps(); P];
            for (c, xv) in xb.iter().enumerate() {
                // SAFETY: `xv` is 8 readable `f32`s (32 bytes) and the load is unaligned.
                #[allow(unsafe_code)]
                let xv = _mm512_castpd_ps(_mm512_broadcast_f64x4(unsafe {
                    _mm256_loadu_pd(xv.as_ptr().cast::<f64>())
                }));
                for k in 0..P {
                    // SAFETY: the chunk is 16 readable `u16`s (32 bytes) and the load is
                    // unaligned (the chunk is aligned too, [`PairChunk`]).
                    #[allow(unsafe_code)]
                    let bv = _mm512_cvtph_ps(unsafe {
                        _mm256_loadu_si256(bb[k][c].0.as_ptr().cast::<__m256i>())
                    });
                    acc[k] = _mm512_add_ps(acc[k], _mm512_mul_ps(bv, xv));
                }
            }
            for k in 0..P {
                // SAFETY: `__m512` and `[f32; 16]` have the same size and every bit pattern
                // is a valid value of both.
                #[allow(unsafe_code)]
                let lanes = unsafe { std::mem::transmute::<__m512, [f32; 2 * LANES]>(acc[k]) };
                for (h, half) in lanes.as_chunks::<LANES>().0.iter().enumerate() {
                    total[k][h] += half.iter().map(|&a| f64::from(a)).sum::<f64>();
                }
            }
        }
        let basis = self.basis();
        for (k, t) in total.iter().enumerate() {
            for (h, &d) in t.iter().enumerate() {
                let r = 2 * (first + k) + h;
                if r >= self.n_components {
                    continue;
                }
                let tail: f32 = basis[r * p + n * LANES..(r + 1) * p]
                    .iter()
                    .zip(xt)
                    .map(|(&b, xj)| b * xj)
                    .sum();
                out[r] = (d + f64::from(tail) - self.bias[r]) as f32;
            }
        }
        P
    }

    /// The pass structure shared by every build: [`ROWS_PER_PASS`] rows per pass over `x`,
    /// then 4, 2 and 1 for the remainder. `widen` turns a chunk of stored basis values into
    /// `f32`, `widen1` one value of the ragged tail; both must be exact.
    #[inline(always)]
    fn project_rows<E: Copy>(
        &self,
        basis: &[E],
        x: &[f32],
        out: &mut [f32],
        widen: impl Fn(&[E; LANES]) -> [f32; LANES] + Copy,
        widen1: impl Fn(E) -> f32 + Copy,
    ) {
        let p = self.n_features;
        let mut rows = basis.chunks_exact(p);
        let mut outs = out.iter_mut().zip(&self.bias);
        let mut remaining = self.n_components;
        while remaining > 0 {
            if remaining >= ROWS_PER_PASS {
                let d = dot_rows::<E, ROWS_PER_PASS>(&mut rows, x, widen, widen1);
                emit(d, &mut outs);
                remaining -= ROWS_PER_PASS;
            } else if remaining >= 4 {
                emit(dot_rows::<E, 4>(&mut rows, x, widen, widen1), &mut outs);
                remaining -= 4;
            } else if remaining >= 2 {
                emit(dot_rows::<E, 2>(&mut rows, x, widen, widen1), &mut outs);
                remaining -= 2;
            } else {
                emit(dot_rows::<E, 1>(&mut rows, x, widen, widen1), &mut outs);
                remaining -= 1;
            }
        }
    }

    /// The projection onto its first `k` components (at least 1, at most all), for measuring
    /// how the projection's cost grows with the number of components.
    pub fn first_components(&self, k: usize) -> Projection {
        let k = k.clamp(1, self.n_components);
        Projection::new(
            self.mean.clone(),
            self.basis()[..k * self.n_features].to_vec(),
            k,
            self.n_features,
        )
        .expect("a prefix of a valid basis is valid")
    }

    /// This projection streaming its basis the way `how` names, for measuring what each way
    /// costs on this CPU (every way gives the same bits): `None` when the CPU cannot stream it
    /// that way, or when `how` is an `f16` way and the basis is not half precision.
    pub fn streaming(&self, how: Streaming) -> Option<Projection> {
        let bits = || -> Option<Vec<u16>> {
            self.half_exact.then(|| {
                self.basis()
                    .iter()
                    .map(|&b| half::f16::from_f32(b).to_bits())
                    .collect()
            })
        };
        let half = match how {
            Streaming::F32 => None,
            Streaming::F16Rows if can_stream_f16() => Some(HalfCopy::Rows(bits()?)),
            Streaming::F16Pairs if can_stream_pairs() => Some(HalfCopy::Pairs(pair_rows(
                &bits()?,
                self.n_components,
                self.n_features,
            ))),
            _ => return None,
        };
        Some(Projection {
            half,
            ..self.clone()
        })
    }

    /// Like [`Projection::project`], but returns an error instead of panicking on a length
    /// mismatch.
    ///
    /// # Errors
    ///
    /// [`ProjectionError::Length`] if `x.len() != n_features` (`"input"`) or
    /// `out.len() != n_components` (`"output"`); `out` is then left untouched.
    pub fn try_project(&self, x: &[f32], out: &mut [f32]) -> Result<(), ProjectionError> {
        if x.len() != self.n_features {
            return Err(ProjectionError::Length {
                what: "input",
                expected: self.n_features,
                actual: x.len(),
            });
        }
        if out.len() != self.n_components {
            return Err(ProjectionError::Length {
                what: "output",
                expected: self.n_components,
                actual: out.len(),
            });
        }
        self.project(x, out);
        Ok(())
    }

    /// Straightforward reference: `sum_j basis[k][j] * (x[j] - mean[j])` in `f64`, one row at a
    /// time, allocating the result. For tests and offline checks, not for the tick path.
    ///
    /// # Panics
    ///
    /// If `x.len() != n_features`.
    pub fn project_reference(&self, x: &[f32]) -> Vec<f64> {
        assert_eq!(x.len(), self.n_features, "input window length");
        self.basis()
            .chunks_exact(self.n_features)
            .map(|row| {
                let mut s = 0.0f64;
                for j in 0..self.n_features {
                    s += f64::from(row[j]) * (f64::from(x[j]) - f64::from(self.mean[j]));
                }
                s
            })
            .collect()
    }
}

/// The number of basis values `n_components x n_features`, both nonzero.
fn size(n_components: usize, n_features: usize) -> Result<usize, ProjectionError> {
    if n_features == 0 {
        return Err(ProjectionError::NoFeatures);
    }
    if n_components == 0 {
        return Err(ProjectionError::NoComponents);
    }
    n_components
        .checked_mul(n_features)
        .ok_or(ProjectionError::SizeOverflow {
            n_components,
            n_features,
        })
}

/// Whether this CPU has what [`Projection::project`]'s paired `f16` loop needs (AVX-512F) and is
/// of the generations that run 512-bit arithmetic at full clock, so that a half-precision basis
/// is worth a paired copy. AVX-512 VBMI2 marks those (Ice Lake and later, Zen 4 and later): the
/// first AVX-512 CPUs (Skylake-SP to Cooper Lake, which lack it) lower their clock for 512-bit
/// floating-point work, which a tick's 10 us burst every 50 ms would pay for anew each time.
fn can_stream_pairs() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vbmi2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU has what [`Projection::project`]'s `f16` loop needs (AVX2 and F16C), so a
/// half-precision basis is worth a packed copy.
fn can_stream_f16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("f16c")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Shape and finiteness checks shared by [`Projection::new`] and [`Projection::validate`].
fn check_shape(
    mean: &[f32],
    basis: &[f32],
    n_components: usize,
    n_features: usize,
) -> Result<(), ProjectionError> {
    let expected = size(n_components, n_features)?;
    if mean.len() != n_features {
        return Err(ProjectionError::Length {
            what: "mean",
            expected: n_features,
            actual: mean.len(),
        });
    }
    if basis.len() != expected {
        return Err(ProjectionError::Length {
            what: "basis",
            expected,
            actual: basis.len(),
        });
    }
    for (what, v) in [("mean", mean), ("basis", basis)] {
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(ProjectionError::NonFinite { what, index });
        }
    }
    Ok(())
}

/// Writes `dot - bias` for each of the `R` rows just computed.
#[inline(always)]
fn emit<'a, const R: usize>(
    dots: [f64; R],
    outs: &mut impl Iterator<Item = (&'a mut f32, &'a f64)>,
) {
    for d in dots {
        if let Some((o, &b)) = outs.next() {
            *o = (d - b) as f32;
        }
    }
}

/// Dot products of the next `R` rows of `rows` with `x`, in one pass over `x`.
///
/// Each row keeps `[f32; LANES]` partial sums, so the inner loop has no loop-carried dependency
/// across lanes and vectorises. Every [`BLOCK_CHUNKS`] chunks the lanes are flushed into an `f64`
/// total, so no `f32` running sum is longer than `BLOCK_CHUNKS` terms; the ragged tail (fewer
/// than `LANES` values) is added per row.
#[inline(always)]
fn dot_rows<'a, E: Copy + 'a, const R: usize>(
    rows: &mut impl Iterator<Item = &'a [E]>,
    x: &[f32],
    widen: impl Fn(&[E; LANES]) -> [f32; LANES],
    widen1: impl Fn(E) -> f32,
) -> [f64; R] {
    let (xc, xt) = x.as_chunks::<LANES>();
    let n = xc.len();
    let rows: [&[E]; R] = std::array::from_fn(|_| rows.next().unwrap_or(&[]));
    let body: [&[[E; LANES]]; R] = rows.map(|r| &r.as_chunks::<LANES>().0[..n]);
    let mut total = [0.0f64; R];
    for (blk, xb) in xc.chunks(BLOCK_CHUNKS).enumerate() {
        let start = blk * BLOCK_CHUNKS;
        // Cut every row to exactly this block of `x`, so the indexing below is in bounds.
        let bb: [&[[E; LANES]]; R] = body.map(|b| &b[start..start + xb.len()]);
        let mut acc = [[0.0f32; LANES]; R];
        for (c, xv) in xb.iter().enumerate() {
            for r in 0..R {
                let bv = widen(&bb[r][c]);
                for l in 0..LANES {
                    acc[r][l] += bv[l] * xv[l];
                }
            }
        }
        for r in 0..R {
            total[r] += acc[r].iter().map(|&a| f64::from(a)).sum::<f64>();
        }
    }
    for r in 0..R {
        let tail: f32 = rows[r][n * LANES..]
            .iter()
            .zip(xt)
            .map(|(&b, xj)| widen1(b) * xj)
            .sum();
        total[r] += f64::from(tail);
    }
    total
}

/// Eight `f16` values (as bits) widened to `f32` with one F16C instruction; exact.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
#[inline]
fn widen_f16x8(h: &[u16; LANES]) -> [f32; LANES] {
    use std::arch::x86_64::{__m128i, __m256, _mm_loadu_si128, _mm256_cvtph_ps};
    // SAFETY: `h` is 16 readable bytes and the load is unaligned; `__m256` and `[f32; 8]` have
    // the same size and every bit pattern is a valid value of both.
    #[allow(unsafe_code)]
    unsafe {
        let v = _mm_loadu_si128(h.as_ptr().cast::<__m128i>());
        std::mem::transmute::<__m256, [f32; LANES]>(_mm256_cvtph_ps(v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn random_vec(rng: &mut ChaCha8Rng, len: usize, scale: f32, offset: f32) -> Vec<f32> {
        (0..len)
            .map(|_| offset + scale * rng.sample::<f32, _>(StandardNormal))
            .collect()
    }

    /// Random projection with unit-norm basis rows and a mean of the given magnitude.
    fn random_projection(rng: &mut ChaCha8Rng, t: usize, p: usize, mean_scale: f32) -> Projection {
        let mut basis = random_vec(rng, t * p, 1.0, 0.0);
        for row in basis.chunks_exact_mut(p) {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter_mut().for_each(|v| *v /= norm);
        }
        let mean = random_vec(rng, p, mean_scale, 0.0);
        Projection::new(mean, basis, t, p).unwrap()
    }

    /// `max_k |out_k - ref_k|` over `scale`, where `scale = max(1, max_k |ref_k|)`.
    fn max_rel_err(out: &[f32], reference: &[f64]) -> f64 {
        let scale = reference.iter().fold(1.0f64, |m, r| m.max(r.abs()));
        out.iter()
            .zip(reference)
            .map(|(&o, &r)| (f64::from(o) - r).abs())
            .fold(0.0, f64::max)
            / scale
    }

    #[test]
    fn pca_fast_projection_matches_reference_on_random_windows() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut worst = 0.0f64;
        for &(t, p) in &[
            (1, 1),
            (1, 7),
            (2, 8),
            (3, 9),
            (4, 16),
            (5, 17),
            (7, 100),
            (8, 1001),
            (35, 13013),
            (80, 13013),
        ] {
            let proj = random_projection(&mut rng, t, p, 1.0);
            let mut out = vec![0.0f32; t];
            for _ in 0..20 {
                let x = random_vec(&mut rng, p, 1.0, 0.0);
                proj.project(&x, &mut out);
                let reference = proj.project_reference(&x);
                let err = max_rel_err(&out, &reference);
                worst = worst.max(err);
                assert!(err < 1e-5, "t={t} p={p}: error {err}");
            }
        }
        eprintln!("worst relative error on random windows: {worst:e}");
    }

    /// The AVX2 loop and the portable one give the same bits, so a model's scores do not
    /// depend on the CPU it runs on (on a CPU without AVX2 both calls take the portable loop).
    #[test]
    fn pca_avx2_and_portable_paths_give_the_same_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for &(t, p) in &[
            (1, 5),
            (3, 9),
            (8, 1001),
            (13, 4576),
            (40, 4576),
            (35, 13013),
        ] {
            let proj = random_projection(&mut rng, t, p, 100.0);
            let (mut fast, mut portable) = (vec![0.0f32; t], vec![0.0f32; t]);
            for _ in 0..5 {
                let x = random_vec(&mut rng, p, 50.0, 1000.0);
                proj.project(&x, &mut fast);
                proj.project_portable(&x, &mut portable);
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&fast), bits(&portable), "t={t} p={p}");
            }
        }
    }

    /// The AVX-512 loop over the paired copy, the F16C loop over the half-size copy, the AVX2
    /// loop and the portable loop over the `f32` copy of a half-precision basis all give the
    /// same bits. Each loop is called directly when the CPU has what it needs, so the test
    /// compares them and not the dispatch; on a CPU without AVX-512 or F16C only the loops it
    /// has are compared.
    #[test]
    fn pca_f16c_and_portable_paths_give_the_same_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        for &(t, p) in &[
            (1, 5),
            (3, 9),
            (2, 16),
            (8, 1001),
            (13, 4576),
            (41, 4576),
            (219, 1366),
            (35, 13013),
        ] {
            let proj = random_projection(&mut rng, t, p, 100.0)
                .rounded_to_f16()
                .unwrap();
            assert!(proj.is_half_precision(), "t={t} p={p}");
            assert_eq!(
                proj.half.is_some(),
                can_stream_pairs() || can_stream_f16(),
                "the packed copy"
            );
            let f16_bits: Vec<u16> = proj
                .basis()
                .iter()
                .map(|&b| half::f16::from_f32(b).to_bits())
                .collect();
            let pairs = pair_rows(&f16_bits, t, p);
            assert_eq!(
                matches!(proj.half, Some(HalfCopy::Pairs(_))),
                can_stream_pairs(),
                "the paired copy where the CPU streams it"
            );
            let (mut dispatched, mut portable) = (vec![0.0f32; t], vec![0.0f32; t]);
            for _ in 0..5 {
                let x = random_vec(&mut rng, p, 50.0, 1000.0);
                proj.project(&x, &mut dispatched);
                proj.project_portable(&x, &mut portable);
                assert_eq!(bits(&dispatched), bits(&portable), "t={t} p={p}");
                #[cfg(target_arch = "x86_64")]
                {
                    let mut direct = vec![0.0f32; t];
                    if can_stream_pairs() {
                        // SAFETY: the CPU has AVX-512F (checked just above).
                        #[allow(unsafe_code)]
                        unsafe {
                            proj.project_avx512(&pairs, &x, &mut direct)
                        };
                        assert_eq!(bits(&direct), bits(&portable), "avx512 t={t} p={p}");
                    }
                    if can_stream_f16() {
                        // SAFETY: the CPU has AVX2 and F16C (checked just above).
                        #[allow(unsafe_code)]
                        unsafe {
                            proj.project_f16c(&f16_bits, &x, &mut direct)
                        };
                        assert_eq!(bits(&direct), bits(&portable), "f16c t={t} p={p}");
                    }
                    if std::arch::is_x86_feature_detected!("avx2") {
                        // SAFETY: the CPU has AVX2 (checked just above).
                        #[allow(unsafe_code)]
                        unsafe {
                            proj.project_avx2(&x, &mut direct)
                        };
                        assert_eq!(bits(&direct), bits(&portable), "avx2 t={t} p={p}");
                    }
                }
            }
        }
    }

    /// The paired copy holds each pair's chunks side by side, a last row alone beside zeros,
    /// and no ragged tail.
    #[test]
    fn pairing_the_rows_interleaves_their_whole_chunks() {
        // 3 rows of 17 values: 2 whole chunks and a tail of 1 each.
        let bits: Vec<u16> = (0..51).collect();
        let chunks = pair_rows(&bits, 3, 17);
        assert_eq!(chunks.len(), 2 * 2);
        assert!(
            chunks
                .iter()
                .all(|c| (c as *const PairChunk).addr().is_multiple_of(32))
        );
        let pairs: Vec<u16> = chunks.iter().flat_map(|c| c.0).collect();
        let chunk = |r: u16, c: u16| (0..8).map(move |l| r * 17 + c * 8 + l);
        let expected: Vec<u16> = chunk(0, 0)
            .chain(chunk(1, 0))
            .chain(chunk(0, 1))
            .chain(chunk(1, 1))
            .chain(chunk(2, 0))
            .chain([0; 8])
            .chain(chunk(2, 1))
            .chain([0; 8])
            .collect();
        assert_eq!(pairs, expected);
        let copy = HalfCopy::Pairs(chunks);
        assert_eq!(copy.len(), copy.expected_len(3, 17));
    }

    /// Rounding to `f16` is to the nearest value (relative error at most 2^-11 for values in
    /// the normal range), idempotent, recognised on construction and after a round trip
    /// through the model file's format, and moves unit-axis scores by little; a basis with
    /// one value that is not an `f16` keeps the `f32` path.
    #[test]
    fn rounding_the_basis_to_f16_is_nearest_idempotent_and_survives_serialisation() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (t, p) = (12, 4576);
        let full = random_projection(&mut rng, t, p, 10.0);
        assert!(!full.is_half_precision());
        let rounded = full.rounded_to_f16().unwrap();
        assert!(rounded.is_half_precision());
        for (&b, &h) in full.basis().iter().zip(rounded.basis()) {
            if b.abs() >= 6.2e-5 {
                assert!((b - h).abs() <= b.abs() * 2f32.powi(-11), "{b} -> {h}");
            } else {
                assert!((b - h).abs() <= 2f32.powi(-25), "{b} -> {h}");
            }
        }
        assert_eq!(rounded.rounded_to_f16().unwrap(), rounded);
        let back: Projection =
            postcard::from_bytes(&postcard::to_allocvec(&rounded).unwrap()).unwrap();
        assert_eq!(back, rounded);
        assert!(back.is_half_precision());
        let x = random_vec(&mut rng, p, 1.0, 0.0);
        let (a, b) = (full.project_reference(&x), rounded.project_reference(&x));
        let scale = a.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for (k, (a, b)) in a.iter().zip(&b).enumerate() {
            assert!((a - b).abs() < 1e-3 * scale, "component {k}: {a} vs {b}");
        }
        let mut basis = rounded.basis().to_vec();
        basis[p + 7] = f32::from_bits(basis[p + 7].to_bits() ^ 1);
        let mixed = Projection::new(rounded.mean().to_vec(), basis, t, p).unwrap();
        assert!(!mixed.is_half_precision());
        let huge = Projection::new(vec![0.0], vec![1e6], 1, 1).unwrap();
        assert_eq!(
            huge.rounded_to_f16(),
            Err(ProjectionError::NonFinite {
                what: "basis",
                index: 0
            })
        );
    }

    /// Windows with the magnitudes of the real channels (positions in degrees, altitude in
    /// thousands of feet, heading in hundreds of degrees) and small deviations, projected on 35
    /// axes of a PCA fitted to such windows. Error bounds: relative to the largest score of the
    /// window, and relative to each component's spread over the training windows.
    #[test]
    #[cfg(feature = "train")]
    fn pca_fast_projection_matches_f64_formula_on_realistic_magnitudes() {
        const SAMPLES: usize = 1001;
        const CHANNELS: usize = 13;
        let p = SAMPLES * CHANNELS;
        // Typical level and within-set spread per channel: lon, lat (deg), alt (ft), eas (kt),
        // alpha, beta, gamma, roll, pitch, yaw (deg), p, q, r (deg/s).
        let level = [
            -75.47, 37.94, 8000.0, 140.0, 4.0, 0.0, 0.0, 45.0, 4.0, 180.0, 0.0, 0.0, 0.0,
        ];
        let spread = [
            0.01, 0.01, 2000.0, 20.0, 2.0, 1.0, 2.0, 5.0, 2.0, 90.0, 5.0, 3.0, 5.0,
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let window = |rng: &mut ChaCha8Rng| -> Vec<f32> {
            let mut x = Vec::with_capacity(p);
            for c in 0..CHANNELS {
                let base = level[c] + spread[c] * rng.sample::<f64, _>(StandardNormal);
                let drift = 0.2 * spread[c] * rng.sample::<f64, _>(StandardNormal);
                let wiggle = 0.05 * spread[c] * rng.sample::<f64, _>(StandardNormal);
                let freq = 0.5 + rng.random::<f64>();
                for s in 0..SAMPLES {
                    let tau = s as f64 / (SAMPLES - 1) as f64;
                    let v = base
                        + drift * tau
                        + wiggle * (std::f64::consts::TAU * freq * tau).sin()
                        + 1e-3 * spread[c] * rng.sample::<f64, _>(StandardNormal);
                    x.push(v as f32);
                }
            }
            x
        };
        let n = 120;
        let train: Vec<f32> = (0..n).flat_map(|_| window(&mut rng)).collect();
        let fit = crate::train::pca::fit_pca(&train, n, p, 1.0, Some(35)).unwrap();
        let proj = fit.to_projection().unwrap();
        let t = proj.n_components();
        assert_eq!(t, 35);
        let spread_k: Vec<f64> = fit.singular_values[..t]
            .iter()
            .map(|s| s / ((n - 1) as f64).sqrt())
            .collect();
        let mut out = vec![0.0f32; t];
        let (mut worst_norm, mut worst_spread) = (0.0f64, 0.0f64);
        for _ in 0..50 {
            let x = window(&mut rng);
            proj.project(&x, &mut out);
            let reference = proj.project_reference(&x);
            worst_norm = worst_norm.max(max_rel_err(&out, &reference));
            for k in 0..t {
                let e = (f64::from(out[k]) - reference[k]).abs() / spread_k[k];
                worst_spread = worst_spread.max(e);
            }
        }
        eprintln!(
            "realistic windows, t = {t}: worst error {worst_norm:e} of the largest score, \
             {worst_spread:e} of a component's spread"
        );
        assert!(worst_norm < 1e-4, "relative error {worst_norm}");
        assert!(worst_spread < 1e-2, "error / spread {worst_spread}");
    }

    proptest! {
        #[test]
        fn pca_fast_projection_matches_reference_any_shape(
            t in 1usize..12,
            p in 1usize..300,
            seed in any::<u64>(),
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let proj = random_projection(&mut rng, t, p, 3.0);
            let x = random_vec(&mut rng, p, 1.0, 0.0);
            let mut out = vec![0.0f32; t];
            proj.project(&x, &mut out);
            let err = max_rel_err(&out, &proj.project_reference(&x));
            prop_assert!(err < 1e-5, "error {}", err);
        }
    }

    #[test]
    fn pca_validate_rejects_inconsistent_lengths() {
        let ok = |t: usize, p: usize| (vec![0.5f32; p], vec![0.25f32; t * p], t, p);
        let (m, b, t, p) = ok(3, 10);
        assert!(Projection::new(m, b, t, p).is_ok());

        let (m, b, t, p) = ok(3, 10);
        assert_eq!(
            Projection::new(m[..9].to_vec(), b, t, p),
            Err(ProjectionError::Length {
                what: "mean",
                expected: 10,
                actual: 9
            })
        );
        let (m, b, t, p) = ok(3, 10);
        assert_eq!(
            Projection::new(m, b[..29].to_vec(), t, p),
            Err(ProjectionError::Length {
                what: "basis",
                expected: 30,
                actual: 29
            })
        );
        let (m, b, _, p) = ok(3, 10);
        assert!(matches!(
            Projection::new(m, b, 4, p),
            Err(ProjectionError::Length { what: "basis", .. })
        ));
        assert_eq!(
            Projection::new(vec![], vec![], 0, 0),
            Err(ProjectionError::NoFeatures)
        );
        assert_eq!(
            Projection::new(vec![1.0], vec![], 0, 1),
            Err(ProjectionError::NoComponents)
        );
        assert!(matches!(
            Projection::new(vec![1.0; 4], vec![], usize::MAX, 4),
            Err(ProjectionError::SizeOverflow { .. })
        ));
        let (m, mut b, t, p) = ok(3, 10);
        b[17] = f32::NAN;
        assert_eq!(
            Projection::new(m, b, t, p),
            Err(ProjectionError::NonFinite {
                what: "basis",
                index: 17
            })
        );
        let (mut m, b, t, p) = ok(3, 10);
        m[2] = f32::INFINITY;
        assert_eq!(
            Projection::new(m, b, t, p),
            Err(ProjectionError::NonFinite {
                what: "mean",
                index: 2
            })
        );
    }

    /// Mirror of the serialised form with public fields, to write corrupted files.
    #[derive(Serialize)]
    struct RawFile {
        mean: Vec<f32>,
        basis: Vec<f32>,
        n_components: usize,
        n_features: usize,
    }

    /// The basis sits on 32-byte boundaries (every row of the shipped models' width too), its
    /// padding is invisible, and a projection is written as the plain fields: the same bytes
    /// as the mirror of the file format, for widths that need padding and widths that do not.
    #[test]
    fn basis_is_aligned_and_written_as_a_plain_f32_sequence() {
        let mut rng = ChaCha8Rng::seed_from_u64(19);
        for &(t, p) in &[(1, 1), (3, 9), (5, 13), (41, 4576)] {
            let proj = random_projection(&mut rng, t, p, 2.0);
            assert_eq!(proj.basis().len(), t * p);
            assert_eq!(proj.basis().as_ptr() as usize % 32, 0, "t={t} p={p}");
            if p % LANES == 0 {
                for k in 0..t {
                    assert_eq!(proj.axis(k).as_ptr() as usize % 32, 0, "row {k}");
                }
            }
            let raw = RawFile {
                mean: proj.mean().to_vec(),
                basis: proj.basis().to_vec(),
                n_components: t,
                n_features: p,
            };
            let bytes = postcard::to_allocvec(&proj).unwrap();
            assert_eq!(bytes, postcard::to_allocvec(&raw).unwrap(), "t={t} p={p}");
            assert_eq!(postcard::from_bytes::<Projection>(&bytes).unwrap(), proj);
        }
    }

    /// `validate` checks the stored blocks themselves (count, zero padding, the packed copy's
    /// length) before anything slices them, and equality is over the stored values as `f32`.
    #[test]
    fn validate_checks_the_stored_blocks_and_equality_is_over_values() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let proj = random_projection(&mut rng, 3, 5, 1.0)
            .rounded_to_f16()
            .unwrap();
        let mut extra = proj.clone();
        extra.basis.push(Lanes::default());
        assert_eq!(
            extra.validate(),
            Err(ProjectionError::Length {
                what: "basis",
                expected: 15,
                actual: 24
            })
        );
        let mut padded = proj.clone();
        padded.basis[1].0[7] = 1.0;
        assert_eq!(
            padded.validate(),
            Err(ProjectionError::Padding { index: 15 })
        );
        let mut half = proj.clone();
        half.half = Some(HalfCopy::Rows(vec![0; 14]));
        assert_eq!(
            half.validate(),
            Err(ProjectionError::Length {
                what: "half-precision basis",
                expected: 15,
                actual: 14
            })
        );
        half.half = Some(HalfCopy::Pairs(vec![PairChunk::default(); 1]));
        assert_eq!(
            half.validate(),
            Err(ProjectionError::Length {
                what: "half-precision basis",
                expected: 0,
                actual: 16
            })
        );
        assert_eq!(proj.validate(), Ok(()));

        let mut basis = proj.basis().to_vec();
        basis[0] = 0.0;
        let plus = Projection::new(proj.mean().to_vec(), basis.clone(), 3, 5).unwrap();
        basis[0] = -0.0;
        let minus = Projection::new(proj.mean().to_vec(), basis.clone(), 3, 5).unwrap();
        assert_eq!(plus, minus);
        basis[0] = 0.5;
        assert_ne!(
            plus,
            Projection::new(proj.mean().to_vec(), basis, 3, 5).unwrap()
        );
    }

    #[test]
    fn pca_corrupted_model_file_is_an_error_not_a_panic() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let proj = random_projection(&mut rng, 5, 40, 2.0);
        let bytes = postcard::to_allocvec(&proj).unwrap();
        let back: Projection = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(back, proj);

        // Lengths inconsistent with the declared shape.
        for (t, p, mean_len, basis_len) in [(5, 40, 39, 200), (5, 40, 40, 199), (6, 40, 40, 200)] {
            let raw = RawFile {
                mean: vec![0.0; mean_len],
                basis: vec![0.0; basis_len],
                n_components: t,
                n_features: p,
            };
            let bytes = postcard::to_allocvec(&raw).unwrap();
            assert!(postcard::from_bytes::<Projection>(&bytes).is_err());
        }
        // Truncations and byte flips: any outcome but a panic; whatever loads is valid.
        for cut in 0..bytes.len() {
            assert!(postcard::from_bytes::<Projection>(&bytes[..cut]).is_err());
        }
        for i in 0..bytes.len() {
            for flip in [0x01u8, 0x80, 0xff] {
                let mut b = bytes.clone();
                b[i] ^= flip;
                if let Ok(p) = postcard::from_bytes::<Projection>(&b) {
                    p.validate().unwrap();
                    let mut out = vec![0.0; p.n_components()];
                    p.project(&vec![1.0; p.n_features()], &mut out);
                }
            }
        }
    }

    #[test]
    fn pca_try_project_rejects_wrong_lengths() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let proj = random_projection(&mut rng, 3, 20, 1.0);
        let mut out = [0.0f32; 3];
        assert!(proj.try_project(&[0.0; 20], &mut out).is_ok());
        assert!(matches!(
            proj.try_project(&[0.0; 19], &mut out),
            Err(ProjectionError::Length { what: "input", .. })
        ));
        assert!(matches!(
            proj.try_project(&[0.0; 20], &mut out[..2]),
            Err(ProjectionError::Length { what: "output", .. })
        ));
    }

    #[test]
    #[should_panic(expected = "input window length")]
    fn pca_project_panics_on_wrong_input_length() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let proj = random_projection(&mut rng, 3, 20, 1.0);
        proj.project(&[0.0; 21], &mut [0.0; 3]);
    }
}

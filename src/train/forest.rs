//! Fitting a random forest classifier (Breiman 2001), as in the paper's Section 2.2.
//!
//! Each tree is a CART classification tree grown on a bootstrap sample of the `n` training
//! rows (drawn with replacement, size `n`). At every node `mtry` features are drawn at random
//! without replacement; the split is the one, among all thresholds of those features, that
//! minimizes the weighted Gini impurity of the two children. If none of the drawn features
//! takes two distinct values in the node, more are drawn until one does or all have been
//! tried. A node becomes a leaf when it is pure, holds at most `min_node_size` bootstrap
//! samples, or no feature takes two distinct values in it; the leaf holds the majority class
//! of its bootstrap samples (lowest class among ties). Thresholds lie halfway between the two
//! adjacent distinct values they separate.
//!
//! The out-of-bag (OOB) error after `k` trees is the fraction of rows misclassified by the
//! majority vote (lowest class among ties) of the first `k` trees for which the row was out
//! of bag, among the rows that were out of bag for at least one of them (as R's
//! `randomForest` reports it); [`FitResult::oob_error_by_trees`] gives it for every `k`, the
//! curve of the paper's Figure 3.
//!
//! # Determinism
//!
//! Tree `t` draws all of its randomness from its own `ChaCha8Rng`, seeded with
//! [`ForestParams::seed`] and set to stream `t`. Trees are grown in parallel with rayon and
//! collected in order, so the forest depends only on the data and the parameters, never on
//! the number of threads.
//!
//! # Method
//!
//! Before any tree is grown, every feature's values are replaced by their ranks among the
//! feature's distinct values (a table shared by all trees, read-only). A node's candidate
//! feature is then evaluated by sorting one `u64` per bootstrap sample, packing the rank above
//! the class label, and scanning the sorted keys once while updating the children's class
//! counts and sums of squared counts, so each threshold costs O(1).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::model::forest::{Forest, Node, NodeKind, majority_class};

/// The parameters of [`fit`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ForestParams {
    /// The number of trees, `B` (default 200, as the paper chose from the OOB error curve).
    pub n_trees: usize,
    /// The number of features drawn at each node; `None` (the default) means
    /// `floor(sqrt(n_features))`, at least 1.
    pub mtry: Option<usize>,
    /// Nodes with at most this many bootstrap samples are not split (default 1: grow until
    /// the node is pure or cannot be split; 0 behaves as 1).
    pub min_node_size: usize,
    /// The seed every tree's random number generator derives from (default 0).
    pub seed: u64,
}

impl Default for ForestParams {
    fn default() -> Self {
        ForestParams {
            n_trees: 200,
            mtry: None,
            min_node_size: 1,
            seed: 0,
        }
    }
}

/// What [`fit`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct FitResult {
    /// The fitted forest.
    pub forest: Forest,
    /// Element `k - 1` is the OOB error of the first `k` trees, for `k = 1..=n_trees` (NaN
    /// while no row has been out of bag yet).
    pub oob_error_by_trees: Vec<f64>,
    /// The OOB error of the whole forest: the last element of `oob_error_by_trees`.
    pub oob_error: f64,
}

/// Why [`fit`] refused its inputs.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum FitError {
    /// There are no rows or no features.
    #[error("no data: {n} rows of {d} features")]
    Empty {
        /// The number of rows.
        n: usize,
        /// The number of features.
        d: usize,
    },
    /// The feature matrix is not `n x d`.
    #[error("the feature matrix has {got} values, not {n} rows of {d} features")]
    Shape {
        /// The number of rows.
        n: usize,
        /// The number of features.
        d: usize,
        /// The number of values given.
        got: usize,
    },
    /// There is not one label per row.
    #[error("{got} labels for {n} rows")]
    Labels {
        /// The number of rows.
        n: usize,
        /// The number of labels given.
        got: usize,
    },
    /// The problem is too large for the 32-bit indices of the layout.
    #[error("{what} = {value} is too large")]
    TooLarge {
        /// What was counted.
        what: &'static str,
        /// The count.
        value: usize,
    },
    /// The number of classes is 0 or more than 65536.
    #[error("{n_classes} classes: need 1 to 65536")]
    Classes {
        /// The number of classes given.
        n_classes: usize,
    },
    /// A label is not below the number of classes.
    #[error("row {row} has label {label}, but there are {n_classes} classes")]
    LabelOutOfRange {
        /// The row.
        row: usize,
        /// Its label.
        label: u16,
        /// The number of classes.
        n_classes: usize,
    },
    /// A feature value is NaN or infinite.
    #[error("row {row}, feature {feature} is not finite")]
    NonFinite {
        /// The row.
        row: usize,
        /// The feature.
        feature: usize,
    },
    /// `n_trees` is 0.
    #[error("n_trees must be at least 1")]
    NoTrees,
    /// `mtry` is 0 or more than the number of features.
    #[error("mtry = {mtry}, but must be in 1..={d}")]
    Mtry {
        /// The `mtry` given.
        mtry: usize,
        /// The number of features.
        d: usize,
    },
}

/// Fits a random forest to the `n x d` row-major feature matrix `x` and the class labels `y`
/// (each below `n_classes`), as described in the [module documentation](self).
///
/// # Errors
///
/// A [`FitError`] if the shapes disagree, there is no data, a label is not below
/// `n_classes`, a feature value is not finite, or the parameters are out of range.
pub fn fit(
    x: &[f32],
    n: usize,
    d: usize,
    y: &[u16],
    n_classes: usize,
    params: &ForestParams,
) -> Result<FitResult, FitError> {
    let (mtry, min_node_size) = check_inputs(x, n, d, y, n_classes, params)?;
    let data = RankedData::new(x, n, d, y, n_classes);

    let grown: Vec<GrownTree> = (0..params.n_trees)
        .into_par_iter()
        .map(|t| {
            let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
            rng.set_stream(t as u64);
            grow_tree(&data, mtry, min_node_size, &mut rng)
        })
        .collect();

    // Concatenate the trees, moving their child indices by their offsets.
    let n_nodes: usize = grown.iter().map(|t| t.nodes.len()).sum();
    let too_large = |value| FitError::TooLarge {
        what: "total number of nodes",
        value,
    };
    if u32::try_from(n_nodes).is_err() {
        return Err(too_large(n_nodes));
    }
    let mut nodes = Vec::with_capacity(n_nodes);
    let mut tree_roots = Vec::with_capacity(grown.len());
    for tree in &grown {
        let offset = nodes.len() as u32;
        tree_roots.push(offset);
        nodes.extend(tree.nodes.iter().map(|node| match node.kind() {
            NodeKind::Leaf { .. } => *node,
            NodeKind::Split {
                feature,
                threshold,
                left,
            } => Node::split(feature, threshold, left + offset),
        }));
    }
    let forest = Forest::from_parts(nodes, tree_roots, n_classes, d)
        .expect("a fitted forest is valid by construction");

    let oob_error_by_trees = oob_errors(&forest, x, y, &grown);
    let oob_error = *oob_error_by_trees.last().expect("n_trees >= 1 was checked");
    Ok(FitResult {
        forest,
        oob_error_by_trees,
        oob_error,
    })
}

/// Checks the inputs and returns the resolved `(mtry, min_node_size)`.
fn check_inputs(
    x: &[f32],
    n: usize,
    d: usize,
    y: &[u16],
    n_classes: usize,
    params: &ForestParams,
) -> Result<(usize, usize), FitError> {
    if n == 0 || d == 0 {
        return Err(FitError::Empty { n, d });
    }
    if u32::try_from(n).is_err() {
        return Err(FitError::TooLarge {
            what: "n",
            value: n,
        });
    }
    if d >= u32::MAX as usize {
        return Err(FitError::TooLarge {
            what: "d",
            value: d,
        });
    }
    if n.checked_mul(d) != Some(x.len()) {
        return Err(FitError::Shape { n, d, got: x.len() });
    }
    if y.len() != n {
        return Err(FitError::Labels { n, got: y.len() });
    }
    if n_classes == 0 || n_classes > 1 << 16 {
        return Err(FitError::Classes { n_classes });
    }
    if let Some(row) = y.iter().position(|&label| label as usize >= n_classes) {
        return Err(FitError::LabelOutOfRange {
            row,
            label: y[row],
            n_classes,
        });
    }
    if let Some(at) = x.iter().position(|v| !v.is_finite()) {
        return Err(FitError::NonFinite {
            row: at / d,
            feature: at % d,
        });
    }
    if params.n_trees == 0 {
        return Err(FitError::NoTrees);
    }
    let mtry = params
        .mtry
        .unwrap_or((d as f64).sqrt().floor() as usize)
        .max(1);
    if params.mtry.is_some_and(|m| m == 0 || m > d) {
        return Err(FitError::Mtry {
            mtry: params.mtry.unwrap_or(0),
            d,
        });
    }
    Ok((mtry.min(d), params.min_node_size.max(1)))
}

/// The training data with every feature value replaced by its rank among the feature's
/// distinct values.
struct RankedData<'a> {
    n: usize,
    d: usize,
    y: &'a [u16],
    n_classes: usize,
    /// Column-major ranks: `ranks[f * n + i]` is the rank of `x[i][f]`.
    ranks: Vec<u32>,
    /// `levels[f][r]` is the distinct value of rank `r` of feature `f`, ascending.
    levels: Vec<Vec<f32>>,
}

impl<'a> RankedData<'a> {
    fn new(x: &[f32], n: usize, d: usize, y: &'a [u16], n_classes: usize) -> Self {
        // `+ 0.0` turns -0.0 into 0.0, so that equal values get equal ranks.
        let value = |i: usize, f: usize| x[i * d + f] + 0.0;
        let columns: Vec<(Vec<u32>, Vec<f32>)> = (0..d)
            .into_par_iter()
            .map(|f| {
                let mut order: Vec<u32> = (0..n as u32).collect();
                order.sort_unstable_by(|&a, &b| {
                    value(a as usize, f).total_cmp(&value(b as usize, f))
                });
                let mut ranks = vec![0u32; n];
                let mut levels: Vec<f32> = Vec::new();
                for &i in &order {
                    let v = value(i as usize, f);
                    if levels.last() != Some(&v) {
                        levels.push(v);
                    }
                    ranks[i as usize] = (levels.len() - 1) as u32;
                }
                (ranks, levels)
            })
            .collect();
        let mut ranks = Vec::with_capacity(n * d);
        let mut levels = Vec::with_capacity(d);
        for (r, l) in columns {
            ranks.extend_from_slice(&r);
            levels.push(l);
        }
        RankedData {
            n,
            d,
            y,
            n_classes,
            ranks,
            levels,
        }
    }

    fn column(&self, f: usize) -> &[u32] {
        &self.ranks[f * self.n..(f + 1) * self.n]
    }
}

/// One grown tree, with node indices local to it, and the rows it left out of bag.
struct GrownTree {
    nodes: Vec<Node>,
    oob_rows: Vec<u32>,
}

/// The best split found at a node: samples with rank `<= left_rank` in `feature` go left;
/// `right_rank` is the next distinct rank present in the node.
struct Split {
    feature: usize,
    left_rank: u32,
    right_rank: u32,
}

/// Buffers reused across the nodes of one tree.
struct Scratch {
    /// Sort keys: rank << 16 | label.
    keys: Vec<u64>,
    /// A permutation of the features, partially reshuffled at each node.
    features: Vec<u32>,
    node_counts: Vec<u32>,
    left_counts: Vec<u64>,
    right_counts: Vec<u64>,
}

/// Grows one tree on a bootstrap sample drawn with `rng`.
fn grow_tree(
    data: &RankedData,
    mtry: usize,
    min_node_size: usize,
    rng: &mut ChaCha8Rng,
) -> GrownTree {
    let n = data.n;
    let mut in_bag = vec![0u32; n];
    for _ in 0..n {
        in_bag[rng.random_range(0..n as u32) as usize] += 1;
    }
    let mut samples = Vec::with_capacity(n);
    let mut oob_rows = Vec::new();
    for (i, &count) in in_bag.iter().enumerate() {
        if count == 0 {
            oob_rows.push(i as u32);
        }
        samples.extend(std::iter::repeat_n(i as u32, count as usize));
    }

    let mut scratch = Scratch {
        keys: Vec::with_capacity(n),
        features: (0..data.d as u32).collect(),
        node_counts: vec![0; data.n_classes],
        left_counts: vec![0; data.n_classes],
        right_counts: vec![0; data.n_classes],
    };
    let mut nodes = vec![Node::leaf(0)];
    // (node, start, end): the node's samples are samples[start..end].
    let mut stack = vec![(0usize, 0usize, n)];
    while let Some((at, start, end)) = stack.pop() {
        let range = &mut samples[start..end];
        scratch.node_counts.fill(0);
        for &s in range.iter() {
            scratch.node_counts[data.y[s as usize] as usize] += 1;
        }
        let majority = majority_class(&scratch.node_counts);
        let pure = scratch.node_counts[majority] as usize == range.len();
        let split = if pure || range.len() <= min_node_size {
            None
        } else {
            best_split(data, range, mtry, rng, &mut scratch)
        };
        let Some(split) = split else {
            nodes[at] = Node::leaf(majority as u32);
            continue;
        };
        let column = data.column(split.feature);
        let n_left = partition(range, |s| column[s as usize] <= split.left_rank);
        let levels = &data.levels[split.feature];
        let threshold = midpoint(
            levels[split.left_rank as usize],
            levels[split.right_rank as usize],
        );
        let left = nodes.len();
        nodes.push(Node::leaf(0));
        nodes.push(Node::leaf(0));
        nodes[at] = Node::split(split.feature as u32, threshold, left as u32);
        stack.push((left + 1, start + n_left, end));
        stack.push((left, start, start + n_left));
    }
    GrownTree { nodes, oob_rows }
}

/// The Gini-best split of the node holding `samples` (whose class counts are in
/// `scratch.node_counts`) among `mtry` random features, drawing more if none of those takes
/// two distinct values; `None` if no feature does.
fn best_split(
    data: &RankedData,
    samples: &[u32],
    mtry: usize,
    rng: &mut ChaCha8Rng,
    scratch: &mut Scratch,
) -> Option<Split> {
    let d = data.d;
    let m = samples.len();
    // The score of a split is sum_k L_k^2 / n_L + sum_k R_k^2 / n_R, which is larger exactly
    // when the weighted Gini impurity of the children is smaller; it is at most m, reached
    // when both children are pure.
    let perfect = m as f64;
    let node_sum_sq: u64 = scratch
        .node_counts
        .iter()
        .map(|&c| u64::from(c) * u64::from(c))
        .sum();
    let mut best: Option<Split> = None;
    let mut best_score = f64::NEG_INFINITY;
    for j in 0..d {
        if j >= mtry && best.is_some() {
            break;
        }
        let pick = rng.random_range(j..d);
        scratch.features.swap(j, pick);
        let feature = scratch.features[j] as usize;
        let column = data.column(feature);

        scratch.keys.clear();
        let (mut lo, mut hi) = (u32::MAX, 0);
        for &s in samples {
            let rank = column[s as usize];
            lo = lo.min(rank);
            hi = hi.max(rank);
            scratch
                .keys
                .push(u64::from(rank) << 16 | u64::from(data.y[s as usize]));
        }
        if lo == hi {
            continue;
        }
        scratch.keys.sort_unstable();

        scratch.left_counts.fill(0);
        for (r, &c) in scratch.right_counts.iter_mut().zip(&scratch.node_counts) {
            *r = u64::from(c);
        }
        let (mut left_sq, mut right_sq) = (0u64, node_sum_sq);
        for i in 0..m - 1 {
            let key = scratch.keys[i];
            let class = (key & 0xffff) as usize;
            left_sq += 2 * scratch.left_counts[class] + 1;
            scratch.left_counts[class] += 1;
            right_sq -= 2 * scratch.right_counts[class] - 1;
            scratch.right_counts[class] -= 1;
            let (rank, next_rank) = ((key >> 16) as u32, (scratch.keys[i + 1] >> 16) as u32);
            if rank != next_rank {
                let n_left = (i + 1) as f64;
                let score = left_sq as f64 / n_left + right_sq as f64 / (m as f64 - n_left);
                if score > best_score {
                    best_score = score;
                    best = Some(Split {
                        feature,
                        left_rank: rank,
                        right_rank: next_rank,
                    });
                }
            }
        }
        if best_score >= perfect {
            break;
        }
    }
    best
}

/// Moves the elements satisfying `goes_left` to the front and returns how many there are.
fn partition(v: &mut [u32], goes_left: impl Fn(u32) -> bool) -> usize {
    let mut n_left = 0;
    for i in 0..v.len() {
        if goes_left(v[i]) {
            v.swap(n_left, i);
            n_left += 1;
        }
    }
    n_left
}

/// A threshold `t` with `a <= t < b` halfway between `a < b`, or `a` itself when the halfway
/// point rounds to `b` (adjacent floats), so that `x <= t` separates them exactly.
fn midpoint(a: f32, b: f32) -> f32 {
    let t = ((f64::from(a) + f64::from(b)) * 0.5) as f32;
    if t < b { t } else { a }
}

/// The OOB error of the first `k` trees for every `k`.
fn oob_errors(forest: &Forest, x: &[f32], y: &[u16], grown: &[GrownTree]) -> Vec<f64> {
    let d = forest.n_features();
    let k = forest.n_classes();
    let predictions: Vec<Vec<u16>> = grown
        .par_iter()
        .enumerate()
        .map(|(t, tree)| {
            tree.oob_rows
                .iter()
                .map(|&row| {
                    let row = row as usize;
                    forest.predict_tree(t, &x[row * d..(row + 1) * d]) as u16
                })
                .collect()
        })
        .collect();

    const NONE: usize = usize::MAX;
    let mut votes = vec![0u32; y.len() * k];
    let mut predicted = vec![NONE; y.len()];
    let (mut covered, mut wrong) = (0usize, 0usize);
    let mut errors = Vec::with_capacity(grown.len());
    for (tree, classes) in grown.iter().zip(&predictions) {
        for (&row, &class) in tree.oob_rows.iter().zip(classes) {
            let row = row as usize;
            let row_votes = &mut votes[row * k..(row + 1) * k];
            row_votes[class as usize] += 1;
            let new = majority_class(row_votes);
            let truth = y[row] as usize;
            match predicted[row] {
                NONE => covered += 1,
                old if old != truth => wrong -= 1,
                _ => {}
            }
            if new != truth {
                wrong += 1;
            }
            predicted[row] = new;
        }
        errors.push(if covered == 0 {
            f64::NAN
        } else {
            wrong as f64 / covered as f64
        });
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::StandardNormal;
    use std::time::Instant;

    /// `n` points of `n_classes` Gaussian blobs in `d` dimensions: unit-variance noise around
    /// centers drawn once from N(0, spread^2) with `centers_seed`.
    fn blobs(
        n: usize,
        d: usize,
        n_classes: usize,
        spread: f32,
        centers_seed: u64,
        seed: u64,
    ) -> (Vec<f32>, Vec<u16>) {
        let mut rng = ChaCha8Rng::seed_from_u64(centers_seed);
        let centers: Vec<f32> = (0..n_classes * d)
            .map(|_| spread * rng.sample::<f32, _>(StandardNormal))
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut x = Vec::with_capacity(n * d);
        let mut y = Vec::with_capacity(n);
        for i in 0..n {
            let class = i % n_classes;
            y.push(class as u16);
            for f in 0..d {
                x.push(centers[class * d + f] + rng.sample::<f32, _>(StandardNormal));
            }
        }
        (x, y)
    }

    fn error_rate(forest: &Forest, x: &[f32], y: &[u16]) -> f64 {
        let d = forest.n_features();
        let mut votes = vec![0; forest.n_classes()];
        let wrong = y
            .iter()
            .enumerate()
            .filter(|&(i, &label)| {
                forest.predict_class(&x[i * d..(i + 1) * d], &mut votes) != label as usize
            })
            .count();
        wrong as f64 / y.len() as f64
    }

    fn params(n_trees: usize, seed: u64) -> ForestParams {
        ForestParams {
            n_trees,
            seed,
            ..ForestParams::default()
        }
    }

    #[test]
    fn blobs_accuracy_and_oob_tracks_held_out_error() {
        let (d, k) = (20, 6);
        let (x, y) = blobs(1800, d, k, 0.8, 1, 2);
        let (xt, yt) = blobs(3000, d, k, 0.8, 1, 3);
        let fitted = fit(&x, 1800, d, &y, k, &params(150, 4)).unwrap();
        let test_error = error_rate(&fitted.forest, &xt, &yt);
        let oob = fitted.oob_error;
        eprintln!(
            "blobs: test error {test_error:.4}, OOB {oob:.4}, first tree OOB {:.4}, {} nodes/tree",
            fitted.oob_error_by_trees[0],
            fitted.forest.n_nodes() / fitted.forest.n_trees()
        );
        assert!(1.0 - test_error > 0.9, "accuracy {}", 1.0 - test_error);
        assert!(test_error > 0.0, "the problem should not be trivial");
        assert!(
            (oob - test_error).abs() < 0.03,
            "OOB {oob} vs test {test_error}"
        );
        assert_eq!(fitted.oob_error_by_trees.len(), 150);
        assert_eq!(fitted.oob_error_by_trees[149], oob);
        // More trees help: one tree's OOB error is far above the forest's.
        assert!(fitted.oob_error_by_trees[0] > oob + 0.1);
    }

    #[test]
    fn deterministic_whatever_the_thread_count() {
        let (x, y) = blobs(400, 8, 4, 0.8, 5, 6);
        let run = |threads, seed| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| fit(&x, 400, 8, &y, 4, &params(24, seed)).unwrap())
        };
        let one = run(1, 9);
        let two = run(2, 9);
        assert_eq!(one.forest, two.forest);
        assert_eq!(one.oob_error_by_trees, two.oob_error_by_trees);
        assert_eq!(one, run(2, 9));
        assert_ne!(one.forest, run(2, 10).forest);
    }

    #[test]
    fn fast_predict_equals_reference_on_a_fitted_forest() {
        let (d, k) = (12, 5);
        let (x, y) = blobs(600, d, k, 0.7, 7, 8);
        // 61 trees: not a multiple of the lane width.
        let forest = fit(&x, 600, d, &y, k, &params(61, 1)).unwrap().forest;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut fast, mut slow) = (vec![0.0; k], vec![0.0; k]);
        let mut votes = vec![0; k];
        for _ in 0..1000 {
            let point: Vec<f32> = (0..d)
                .map(|_| 1.5 * rng.sample::<f32, _>(StandardNormal))
                .collect();
            forest.predict_votes(&point, &mut votes);
            let reference: Vec<u32> = (0..k)
                .map(|c| {
                    (0..forest.n_trees())
                        .filter(|&t| forest.predict_tree(t, &point) == c)
                        .count() as u32
                })
                .collect();
            assert_eq!(votes, reference);
            forest.predict_proba(&point, &mut fast);
            forest.predict_proba_reference(&point, &mut slow);
            assert_eq!(fast, slow);
        }
    }

    #[test]
    fn trees_grow_until_pure_on_their_bootstrap_sample() {
        let (d, k) = (6, 3);
        let (x, y) = blobs(300, d, k, 0.5, 12, 13);
        let data = RankedData::new(&x, 300, d, &y, k);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let tree = grow_tree(&data, 2, 1, &mut rng);
        let forest = Forest::from_parts(tree.nodes, vec![0], k, d).unwrap();
        let mut in_bag = 0;
        for i in 0..300 {
            if tree.oob_rows.binary_search(&(i as u32)).is_err() {
                in_bag += 1;
                assert_eq!(
                    forest.predict_tree(0, &x[i * d..(i + 1) * d]),
                    y[i] as usize
                );
            }
        }
        assert!(in_bag > 150);
    }

    #[test]
    fn keeps_drawing_features_past_constant_ones() {
        // Nine constant features and one that separates the classes: with mtry = 1 every tree
        // must still find the split, and nothing else.
        let (n, d) = (40, 10);
        let mut x = vec![1.0; n * d];
        let mut y = vec![0; n];
        for i in 0..n {
            x[i * d + 7] = i as f32;
            y[i] = u16::from(i >= n / 2);
        }
        let p = ForestParams {
            mtry: Some(1),
            ..params(20, 0)
        };
        let forest = fit(&x, n, d, &y, 2, &p).unwrap().forest;
        assert_eq!(forest.n_nodes(), 3 * forest.n_trees());
        assert_eq!(error_rate(&forest, &x, &y), 0.0);
        for node in forest.nodes().iter() {
            if let NodeKind::Split {
                feature, threshold, ..
            } = node.kind()
            {
                assert_eq!(feature, 7);
                // Between the largest in-bag value of class 0 and the smallest of class 1.
                assert!((10.0..29.0).contains(&threshold), "{threshold}");
            }
        }
    }

    #[test]
    fn unsplittable_nodes_become_majority_leaves() {
        // Identical rows with labels 2, 2, 2, 0, 1: every tree is one leaf.
        let x = vec![0.5; 5 * 3];
        let y = [2, 2, 2, 0, 1];
        let fitted = fit(&x, 5, 3, &y, 3, &params(50, 0)).unwrap();
        assert_eq!(fitted.forest.n_nodes(), 50);
        let mut votes = [0; 3];
        assert_eq!(fitted.forest.predict_class(&[0.5; 3], &mut votes), 2);
        assert!(votes[2] > 25, "{votes:?}");
        // A large min_node_size also gives single-leaf trees.
        let (x, y) = blobs(100, 4, 2, 2.0, 0, 0);
        let p = ForestParams {
            min_node_size: 100,
            ..params(10, 0)
        };
        assert_eq!(fit(&x, 100, 4, &y, 2, &p).unwrap().forest.n_nodes(), 10);
    }

    #[test]
    fn thresholds_halfway_or_exact_for_adjacent_floats() {
        assert_eq!(midpoint(0.0, 1.0), 0.5);
        assert_eq!(midpoint(-3.0, -1.0), -2.0);
        let a = 1.0f32;
        let b = f32::from_bits(a.to_bits() + 1);
        assert_eq!(midpoint(a, b), a);
        assert_eq!(midpoint(f32::MAX / 2.0, f32::MAX), 0.75 * f32::MAX);

        // Two rows one ulp apart with different labels are still told apart.
        let x = [a, b, a, b];
        let y = [0, 1, 0, 1];
        let forest = fit(&x, 4, 1, &y, 2, &params(30, 0)).unwrap().forest;
        assert_eq!(error_rate(&forest, &x, &y), 0.0);
        // -0.0 and 0.0 are one value.
        let fitted = fit(&[-0.0, 0.0], 2, 1, &[0, 1], 2, &params(10, 0)).unwrap();
        assert_eq!(fitted.forest.n_nodes(), 10);
    }

    #[test]
    fn rejects_bad_inputs() {
        let p = ForestParams::default();
        let x = [0.0f32; 6];
        assert_eq!(
            fit(&x, 0, 3, &[], 2, &p),
            Err(FitError::Empty { n: 0, d: 3 })
        );
        assert_eq!(
            fit(&x, 3, 3, &[0; 3], 2, &p),
            Err(FitError::Shape { n: 3, d: 3, got: 6 })
        );
        assert_eq!(
            fit(&x, 2, 3, &[0; 3], 2, &p),
            Err(FitError::Labels { n: 2, got: 3 })
        );
        assert_eq!(
            fit(&x, 2, 3, &[0; 2], 0, &p),
            Err(FitError::Classes { n_classes: 0 })
        );
        assert_eq!(
            fit(&x, 2, 3, &[0, 2], 2, &p),
            Err(FitError::LabelOutOfRange {
                row: 1,
                label: 2,
                n_classes: 2
            })
        );
        let mut bad = x;
        bad[4] = f32::NAN;
        assert_eq!(
            fit(&bad, 2, 3, &[0; 2], 2, &p),
            Err(FitError::NonFinite { row: 1, feature: 1 })
        );
        let none = ForestParams {
            n_trees: 0,
            ..p.clone()
        };
        assert_eq!(fit(&x, 2, 3, &[0; 2], 2, &none), Err(FitError::NoTrees));
        for mtry in [0, 4] {
            let bad_mtry = ForestParams {
                mtry: Some(mtry),
                ..p.clone()
            };
            assert_eq!(
                fit(&x, 2, 3, &[0; 2], 2, &bad_mtry),
                Err(FitError::Mtry { mtry, d: 3 })
            );
        }
    }

    /// The fit time of the default 200-tree forest on 4200 rows of 40 features (the paper's
    /// training set size), printed; run with
    /// `cargo test --release --lib fit_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing, not a check"]
    fn fit_timing() {
        let (n, d, k) = (4200, 40, 6);
        let (x, y) = blobs(n, d, k, 0.35, 21, 22);
        let start = Instant::now();
        let fitted = fit(&x, n, d, &y, k, &ForestParams::default()).unwrap();
        let elapsed = start.elapsed();
        let forest = &fitted.forest;
        eprintln!(
            "fit 200 trees on {n} x {d} ({} threads): {elapsed:.2?}; {:.0} nodes/tree, OOB error {:.4}",
            rayon::current_num_threads(),
            forest.n_nodes() as f64 / forest.n_trees() as f64,
            fitted.oob_error
        );
        let point = &x[..d];
        let mut p = vec![0.0; k];
        let reps = 20_000;
        let start = Instant::now();
        for _ in 0..reps {
            forest.predict_proba(std::hint::black_box(point), &mut p);
        }
        let fast = start.elapsed() / reps;
        let start = Instant::now();
        for _ in 0..reps {
            forest.predict_proba_reference(std::hint::black_box(point), &mut p);
        }
        let reference = start.elapsed() / reps;
        eprintln!("predict_proba {fast:.2?}, reference walk {reference:.2?}");
    }
}

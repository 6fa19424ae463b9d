//! A random forest classifier in one flat, cache-friendly array, evaluated without allocation.
//!
//! # Layout
//!
//! Every node of every tree lives in one `Vec<`[`Node`]`>` of 12-byte nodes, so one visit
//! touches one cache line. A tree occupies a contiguous range of that array, starting at its
//! entry of [`Forest::tree_roots`] and ending where the next tree starts (or at the end):
//!
//! * a **split** node holds a feature index, a threshold and the index `left` of its left
//!   child; its right child is `left + 1`. A sample goes left when `x[feature] <= threshold`
//!   and right otherwise (so a NaN feature value goes left);
//! * a **leaf** node marks itself with the reserved feature value `u32::MAX` and holds its
//!   class in the child slot.
//!
//! That is the stored layout (the model file's, and training's). When every field fits, a built
//! or loaded forest keeps its nodes in 8-byte form only (a 16-bit feature and a 16-bit distance
//! to the left child; see `Packed`): the walk then takes two thirds of the cache, and the
//! forest of a shipped model two fifths of the memory it took with both forms. The 12-byte
//! layout is rebuilt from them exactly ([`Forest::nodes`]) when it is written or asked for.
//!
//! Children always come after their parent and inside the parent's tree. [`Forest::validate`]
//! checks that, and every other index, so a forest that passed it (and every [`Forest`] does:
//! the only ways to build one, [`Forest::from_parts`] and deserialization, validate) can
//! neither index out of bounds nor loop when evaluated.
//!
//! # Prediction
//!
//! The class probability of class `k` is the vote fraction of the paper's Section 2.2,
//! `p_k(x) = (1/B) sum_b I(C_b(x) = k)`, where `C_b(x)` is the class of the leaf that tree `b`
//! sends `x` to. [`Forest::predict_votes`] and [`Forest::predict_proba`] walk several trees at
//! a time, interleaved, so that the memory latency of one tree's next node hides behind the
//! others' work; [`Forest::predict_proba_reference`] is the plain one-tree-at-a-time walk they
//! are tested against.

use std::borrow::Cow;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The feature value that marks a leaf.
const LEAF: u32 = u32::MAX;

/// How many trees the fast walk advances together.
const LANES: usize = 8;

/// One node of a tree: a split or a leaf (see the [module documentation](self)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Node {
    /// The split feature, or [`LEAF`].
    feature: u32,
    /// The split threshold; unused (zero) in a leaf.
    threshold: f32,
    /// A split's left child index (the right child is the next node), or a leaf's class.
    child: u32,
}

/// What a [`Node`] is, with its fields.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NodeKind {
    /// A terminal node.
    Leaf {
        /// The class this leaf votes for.
        class: u32,
    },
    /// An internal node.
    Split {
        /// The feature compared.
        feature: u32,
        /// Samples with `x[feature] <= threshold` go left, all others right.
        threshold: f32,
        /// Index in [`Forest::nodes`] of the left child; the right child is `left + 1`.
        left: u32,
    },
}

impl Node {
    /// A leaf voting for `class`.
    pub const fn leaf(class: u32) -> Self {
        Node {
            feature: LEAF,
            threshold: 0.0,
            child: class,
        }
    }

    /// A split on `feature` at `threshold` whose children are at `left` and `left + 1`.
    ///
    /// # Panics
    ///
    /// If `feature` is `u32::MAX`, which is reserved to mark leaves.
    pub const fn split(feature: u32, threshold: f32, left: u32) -> Self {
        assert!(feature != LEAF, "feature u32::MAX is reserved for leaves");
        Node {
            feature,
            threshold,
            child: left,
        }
    }

    /// Whether this node is a leaf.
    pub const fn is_leaf(&self) -> bool {
        self.feature == LEAF
    }

    /// This node's kind and fields.
    pub const fn kind(&self) -> NodeKind {
        if self.is_leaf() {
            NodeKind::Leaf { class: self.child }
        } else {
            NodeKind::Split {
                feature: self.feature,
                threshold: self.threshold,
                left: self.child,
            }
        }
    }

    /// The node a sample `x` moves to from this split node (`left` or `left + 1`).
    #[inline(always)]
    fn next(&self, x: &[f32]) -> u32 {
        self.child + u32::from(x[self.feature as usize] > self.threshold)
    }
}

/// What is wrong with a forest that [`Forest::validate`] rejects.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ForestError {
    /// The forest has no trees, so it has no class probabilities.
    #[error("the forest has no trees")]
    NoTrees,
    /// The forest has no classes, so no leaf can be valid.
    #[error("the forest has no classes")]
    NoClasses,
    /// A count does not fit the 32-bit indices of the layout.
    #[error("{what} = {value} does not fit in 32 bits")]
    TooLarge {
        /// What was counted.
        what: &'static str,
        /// The count.
        value: usize,
    },
    /// The first tree does not start at node 0.
    #[error("tree 0 must start at node 0, but starts at node {root}")]
    FirstRootNotZero {
        /// The first tree's root.
        root: u32,
    },
    /// A tree does not start after the previous tree's root.
    #[error("tree {tree} starts at node {root}, not after the previous tree's root {previous}")]
    RootsNotIncreasing {
        /// The tree.
        tree: usize,
        /// Its root.
        root: u32,
        /// The previous tree's root.
        previous: u32,
    },
    /// A tree starts past the last node.
    #[error("tree {tree} starts at node {root}, but there are only {n_nodes} nodes")]
    RootOutOfRange {
        /// The tree.
        tree: usize,
        /// Its root.
        root: u32,
        /// The number of nodes.
        n_nodes: usize,
    },
    /// A split's children do not come after it.
    #[error("node {node} has children {left} and {left} + 1, which do not come after it")]
    ChildNotAfterParent {
        /// The split node.
        node: usize,
        /// Its left child index.
        left: u32,
    },
    /// A split's children are outside its tree.
    #[error(
        "node {node} has children {left} and {left} + 1, outside its tree (nodes {tree_start}..{tree_end})"
    )]
    ChildOutsideTree {
        /// The split node.
        node: usize,
        /// Its left child index.
        left: u32,
        /// The first node of its tree.
        tree_start: usize,
        /// One past the last node of its tree.
        tree_end: usize,
    },
    /// A split compares a feature the forest does not have.
    #[error("node {node} splits on feature {feature}, but the forest has {n_features} features")]
    FeatureOutOfRange {
        /// The split node.
        node: usize,
        /// Its feature.
        feature: u32,
        /// The number of features.
        n_features: u32,
    },
    /// A split has a NaN or infinite threshold.
    #[error("node {node} has the non-finite threshold {threshold}")]
    NonFiniteThreshold {
        /// The split node.
        node: usize,
        /// Its threshold.
        threshold: f32,
    },
    /// A leaf votes for a class the forest does not have.
    #[error("leaf {node} holds class {class}, but the forest has {n_classes} classes")]
    ClassOutOfRange {
        /// The leaf.
        node: usize,
        /// Its class.
        class: u32,
        /// The number of classes.
        n_classes: u32,
    },
}

/// A random forest classifier: all trees in one flat node array (see the
/// [module documentation](self)).
///
/// Every `Forest` is valid in the sense of [`Forest::validate`]: it is built by
/// [`Forest::from_parts`] or deserialized, and both validate.
#[derive(Debug, Clone, Deserialize)]
#[serde(try_from = "ForestParts")]
pub struct Forest {
    nodes: Nodes,
    tree_roots: Vec<u32>,
    n_classes: u32,
    n_features: u32,
}

/// A forest's nodes, in one form only.
#[derive(Debug, Clone)]
enum Nodes {
    /// The stored 12-byte layout: a forest whose fields do not fit [`Packed`].
    Wide(Vec<Node>),
    /// The 8-byte form the fast walk reads, from which the stored layout is rebuilt exactly
    /// ([`unpack`]).
    Packed(Box<[Packed]>),
}

impl Nodes {
    /// The nodes in the given 12-byte form, packed when they fit ([`pack`]).
    fn of(nodes: Vec<Node>) -> Nodes {
        match pack(&nodes) {
            Some(p) => Nodes::Packed(p),
            None => Nodes::Wide(nodes),
        }
    }

    fn len(&self) -> usize {
        match self {
            Nodes::Wide(n) => n.len(),
            Nodes::Packed(p) => p.len(),
        }
    }
}

impl PartialEq for Forest {
    /// The same trees and dimensions, whichever form holds the nodes.
    fn eq(&self, other: &Forest) -> bool {
        self.tree_roots == other.tree_roots
            && self.n_classes == other.n_classes
            && self.n_features == other.n_features
            && self.nodes() == other.nodes()
    }
}

impl Serialize for Forest {
    /// The stored layout, field for field as it always was: the 12-byte nodes, the roots and
    /// the dimensions.
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        #[serde(rename = "Forest")]
        struct Stored<'a> {
            nodes: &'a [Node],
            tree_roots: &'a [u32],
            n_classes: u32,
            n_features: u32,
        }
        Stored {
            nodes: &self.nodes(),
            tree_roots: &self.tree_roots,
            n_classes: self.n_classes,
            n_features: self.n_features,
        }
        .serialize(s)
    }
}

/// The feature value that marks a leaf in a [`Packed`] node.
const PACKED_LEAF: u16 = u16::MAX;

/// A node as the fast walk reads it: 8 bytes instead of [`Node`]'s 12, so the forest takes
/// two thirds of the cache and a sibling pair (16 bytes) crosses a 64-byte line only when it
/// starts at the line's last node. A split holds its feature and the distance from itself to
/// its left child; a leaf holds [`PACKED_LEAF`] and its class. Built at load time when every
/// feature index, class and child distance fits 16 bits (all shipped models: 4576 features,
/// trees of at most a few thousand nodes); otherwise the walk reads the 12-byte nodes.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(8))]
struct Packed {
    threshold: f32,
    feature: u16,
    /// Split: left child index minus this node's index. Leaf: class.
    rel: u16,
}

/// What the interleaved walk needs of a node, in either form.
trait WalkNode: Copy {
    /// From this node at index `at`: the next node's index for `x`, or `None` at a leaf.
    fn step(&self, at: u32, x: &[f32]) -> Option<u32>;
    /// A leaf's class.
    fn class(&self) -> usize;
}

impl WalkNode for Node {
    #[inline(always)]
    fn step(&self, _at: u32, x: &[f32]) -> Option<u32> {
        (!self.is_leaf()).then(|| self.next(x))
    }
    #[inline(always)]
    fn class(&self) -> usize {
        self.child as usize
    }
}

impl WalkNode for Packed {
    #[inline(always)]
    fn step(&self, at: u32, x: &[f32]) -> Option<u32> {
        (self.feature != PACKED_LEAF).then(|| {
            at + u32::from(self.rel) + u32::from(x[self.feature as usize] > self.threshold)
        })
    }
    #[inline(always)]
    fn class(&self) -> usize {
        self.rel as usize
    }
}

/// The packed form of `nodes`, or `None` when some field does not fit 16 bits or a leaf
/// carries a threshold other than +0 (which [`unpack`] could not give back).
fn pack(nodes: &[Node]) -> Option<Box<[Packed]>> {
    nodes
        .iter()
        .enumerate()
        .map(|(i, n)| match n.kind() {
            NodeKind::Leaf { .. } if n.threshold.to_bits() != 0 => None,
            NodeKind::Leaf { class } => Some(Packed {
                threshold: 0.0,
                feature: PACKED_LEAF,
                rel: u16::try_from(class).ok()?,
            }),
            NodeKind::Split {
                feature,
                threshold,
                left,
            } => {
                let feature = u16::try_from(feature).ok().filter(|&f| f != PACKED_LEAF)?;
                let rel = u16::try_from((left as usize).checked_sub(i)?).ok()?;
                Some(Packed {
                    threshold,
                    feature,
                    rel,
                })
            }
        })
        .collect()
}

/// The 12-byte nodes `packed` was made from ([`pack`]), bit for bit.
fn unpack(packed: &[Packed]) -> Vec<Node> {
    packed
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if p.feature == PACKED_LEAF {
                Node::leaf(u32::from(p.rel))
            } else {
                Node {
                    feature: u32::from(p.feature),
                    threshold: p.threshold,
                    child: i as u32 + u32::from(p.rel),
                }
            }
        })
        .collect()
}

/// The serialized form of a [`Forest`], validated on the way in.
#[derive(Deserialize)]
struct ForestParts {
    nodes: Vec<Node>,
    tree_roots: Vec<u32>,
    n_classes: u32,
    n_features: u32,
}

impl TryFrom<ForestParts> for Forest {
    type Error = ForestError;

    fn try_from(p: ForestParts) -> Result<Self, ForestError> {
        let mut forest = Forest {
            nodes: Nodes::Wide(p.nodes),
            tree_roots: p.tree_roots,
            n_classes: p.n_classes,
            n_features: p.n_features,
        };
        forest.validate()?;
        forest.pack();
        Ok(forest)
    }
}

/// The leaf class the tree at `root` of `nodes` sends `x` to: the plain walk.
#[inline]
fn leaf_class_in<N: WalkNode>(nodes: &[N], root: u32, x: &[f32]) -> usize {
    let mut at = root;
    while let Some(next) = nodes[at as usize].step(at, x) {
        at = next;
    }
    nodes[at as usize].class()
}

/// The index of the largest count, the lowest index among ties (0 for an empty slice).
///
/// This is the forest's majority vote over [`Forest::predict_votes`].
pub fn majority_class(votes: &[u32]) -> usize {
    let mut best = 0;
    for (k, &v) in votes.iter().enumerate() {
        if v > votes[best] {
            best = k;
        }
    }
    best
}

impl Forest {
    /// The forest of its first `k` trees (all of them if `k` is larger), for measuring how the
    /// walk's cost grows with the number of trees.
    pub fn first_trees(&self, k: usize) -> Forest {
        Forest {
            nodes: self.nodes.clone(),
            tree_roots: self.tree_roots[..k.clamp(1, self.tree_roots.len())].to_vec(),
            n_classes: self.n_classes,
            n_features: self.n_features,
        }
    }

    /// The nodes in the 12-byte form, for a test to corrupt (the forest then walks them).
    #[cfg(test)]
    fn wide_mut(&mut self) -> &mut Vec<Node> {
        if let Nodes::Packed(p) = &self.nodes {
            self.nodes = Nodes::Wide(unpack(p));
        }
        match &mut self.nodes {
            Nodes::Wide(n) => n,
            Nodes::Packed(_) => unreachable!("unpacked above"),
        }
    }

    /// Keep the nodes packed, when they fit ([`Nodes::of`]).
    fn pack(&mut self) {
        if let Nodes::Wide(n) = &mut self.nodes {
            self.nodes = Nodes::of(std::mem::take(n));
        }
    }

    /// Assembles a forest from its node array, the index of each tree's root, and its
    /// dimensions, after checking them with [`Forest::validate`].
    pub fn from_parts(
        nodes: Vec<Node>,
        tree_roots: Vec<u32>,
        n_classes: usize,
        n_features: usize,
    ) -> Result<Self, ForestError> {
        let to_u32 = |what, value: usize| {
            u32::try_from(value).map_err(|_| ForestError::TooLarge { what, value })
        };
        let mut forest = Forest {
            n_classes: to_u32("n_classes", n_classes)?,
            n_features: to_u32("n_features", n_features)?,
            nodes: Nodes::Wide(nodes),
            tree_roots,
        };
        forest.validate()?;
        forest.pack();
        Ok(forest)
    }

    /// Checks that evaluating this forest can neither index out of bounds nor loop: it has
    /// trees and classes; tree 0 starts at node 0 and each tree starts after the previous one,
    /// at an existing node; every split's children come after it and lie in its tree; every
    /// feature is below [`Forest::n_features`]; every threshold is finite; every leaf class is
    /// below [`Forest::n_classes`].
    pub fn validate(&self) -> Result<(), ForestError> {
        if self.tree_roots.is_empty() {
            return Err(ForestError::NoTrees);
        }
        if self.n_classes == 0 {
            return Err(ForestError::NoClasses);
        }
        let nodes = self.nodes();
        let n_nodes = nodes.len();
        if u32::try_from(n_nodes).is_err() {
            return Err(ForestError::TooLarge {
                what: "n_nodes",
                value: n_nodes,
            });
        }
        if self.tree_roots[0] != 0 {
            return Err(ForestError::FirstRootNotZero {
                root: self.tree_roots[0],
            });
        }
        for (tree, pair) in self.tree_roots.windows(2).enumerate() {
            if pair[1] <= pair[0] {
                return Err(ForestError::RootsNotIncreasing {
                    tree: tree + 1,
                    root: pair[1],
                    previous: pair[0],
                });
            }
        }
        for (tree, &root) in self.tree_roots.iter().enumerate() {
            if root as usize >= n_nodes {
                return Err(ForestError::RootOutOfRange {
                    tree,
                    root,
                    n_nodes,
                });
            }
        }
        for tree in 0..self.tree_roots.len() {
            let (tree_start, tree_end) = self.tree_range(tree);
            for node in tree_start..tree_end {
                match nodes[node].kind() {
                    NodeKind::Leaf { class } => {
                        if class >= self.n_classes {
                            return Err(ForestError::ClassOutOfRange {
                                node,
                                class,
                                n_classes: self.n_classes,
                            });
                        }
                    }
                    NodeKind::Split {
                        feature,
                        threshold,
                        left,
                    } => {
                        if feature >= self.n_features {
                            return Err(ForestError::FeatureOutOfRange {
                                node,
                                feature,
                                n_features: self.n_features,
                            });
                        }
                        if !threshold.is_finite() {
                            return Err(ForestError::NonFiniteThreshold { node, threshold });
                        }
                        if left as usize <= node {
                            return Err(ForestError::ChildNotAfterParent { node, left });
                        }
                        if left as usize + 1 >= tree_end {
                            return Err(ForestError::ChildOutsideTree {
                                node,
                                left,
                                tree_start,
                                tree_end,
                            });
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// The node range `start..end` of tree `tree`.
    fn tree_range(&self, tree: usize) -> (usize, usize) {
        let start = self.tree_roots[tree] as usize;
        let end = self
            .tree_roots
            .get(tree + 1)
            .map_or(self.nodes.len(), |&r| r as usize);
        (start, end)
    }

    /// The number of trees, `B`.
    pub fn n_trees(&self) -> usize {
        self.tree_roots.len()
    }

    /// The number of nodes, over all trees.
    pub fn n_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// The number of classes: the length of every votes and probabilities buffer.
    pub fn n_classes(&self) -> usize {
        self.n_classes as usize
    }

    /// The number of features: the length of every input.
    pub fn n_features(&self) -> usize {
        self.n_features as usize
    }

    /// All nodes, tree after tree, in the stored 12-byte layout (rebuilt from the packed
    /// form when the forest holds that: a copy, for writing and inspection, not the walk).
    pub fn nodes(&self) -> Cow<'_, [Node]> {
        match &self.nodes {
            Nodes::Wide(n) => Cow::Borrowed(n),
            Nodes::Packed(p) => Cow::Owned(unpack(p)),
        }
    }

    /// The index in [`Forest::nodes`] of each tree's root.
    pub fn tree_roots(&self) -> &[u32] {
        &self.tree_roots
    }

    fn check_input(&self, x: &[f32], out_len: usize) {
        assert_eq!(
            x.len(),
            self.n_features(),
            "input has {} features, the forest {}",
            x.len(),
            self.n_features()
        );
        assert_eq!(
            out_len,
            self.n_classes(),
            "output buffer has {} classes, the forest {}",
            out_len,
            self.n_classes()
        );
    }

    /// The leaf class tree `root` sends `x` to: the plain walk.
    #[inline]
    fn leaf_class(&self, root: u32, x: &[f32]) -> usize {
        match &self.nodes {
            Nodes::Wide(n) => leaf_class_in(n, root, x),
            Nodes::Packed(p) => leaf_class_in(p, root, x),
        }
    }

    /// Calls `vote` with every tree's class for `x`, [`LANES`] trees at a time, on the packed
    /// nodes when there are some.
    #[inline]
    fn for_each_vote(&self, x: &[f32], vote: impl FnMut(usize)) {
        match &self.nodes {
            Nodes::Packed(packed) => self.walk(packed, x, vote),
            Nodes::Wide(nodes) => self.walk(nodes, x, vote),
        }
    }

    /// The interleaved walk over either node form: [`LANES`] trees advance together, so one
    /// tree's cache miss hides behind the others' work.
    #[inline]
    fn walk<N: WalkNode>(&self, nodes: &[N], x: &[f32], mut vote: impl FnMut(usize)) {
        let mut chunks = self.tree_roots.chunks_exact(LANES);
        for chunk in &mut chunks {
            let mut at = [0u32; LANES];
            at.copy_from_slice(chunk);
            loop {
                let mut moved = false;
                for a in &mut at {
                    if let Some(next) = nodes[*a as usize].step(*a, x) {
                        *a = next;
                        moved = true;
                    }
                }
                if !moved {
                    break;
                }
            }
            for a in at {
                vote(nodes[a as usize].class());
            }
        }
        for &root in chunks.remainder() {
            vote(leaf_class_in(nodes, root, x));
        }
    }

    /// Whether the fast walk reads the 8-byte packed nodes (true for every shipped model).
    pub fn is_packed(&self) -> bool {
        matches!(self.nodes, Nodes::Packed(_))
    }

    /// Writes into `votes` (length [`Forest::n_classes`]) how many trees vote for each class.
    /// Does not allocate.
    ///
    /// # Panics
    ///
    /// If `x.len()` is not [`Forest::n_features`] or `votes.len()` not [`Forest::n_classes`].
    pub fn predict_votes(&self, x: &[f32], votes: &mut [u32]) {
        self.check_input(x, votes.len());
        votes.fill(0);
        self.for_each_vote(x, |class| votes[class] += 1);
    }

    /// Writes into `out` (length [`Forest::n_classes`]) each class's probability, the fraction
    /// of trees voting for it. Does not allocate.
    ///
    /// # Panics
    ///
    /// If `x.len()` is not [`Forest::n_features`] or `out.len()` not [`Forest::n_classes`].
    pub fn predict_proba(&self, x: &[f32], out: &mut [f32]) {
        self.check_input(x, out.len());
        out.fill(0.0);
        // Counting in f32 is exact below 2^24 trees.
        self.for_each_vote(x, |class| out[class] += 1.0);
        let b = self.n_trees() as f32;
        for p in out {
            *p /= b;
        }
    }

    /// The majority class for `x`, the lowest class among ties, leaving the votes in `votes`
    /// (as [`Forest::predict_votes`]). Does not allocate.
    ///
    /// # Panics
    ///
    /// As [`Forest::predict_votes`].
    pub fn predict_class(&self, x: &[f32], votes: &mut [u32]) -> usize {
        self.predict_votes(x, votes);
        majority_class(votes)
    }

    /// The class tree `tree` predicts for `x`, the paper's `C_b(x)`.
    ///
    /// # Panics
    ///
    /// If `tree` is not below [`Forest::n_trees`] or `x.len()` is not [`Forest::n_features`].
    pub fn predict_tree(&self, tree: usize, x: &[f32]) -> usize {
        assert_eq!(x.len(), self.n_features(), "wrong number of features");
        self.leaf_class(self.tree_roots[tree], x)
    }

    /// [`Forest::predict_proba`] by the plain walk, one tree after the other, kept as the
    /// reference the fast walk is tested against.
    ///
    /// # Panics
    ///
    /// As [`Forest::predict_proba`].
    pub fn predict_proba_reference(&self, x: &[f32], out: &mut [f32]) {
        self.check_input(x, out.len());
        out.fill(0.0);
        for tree in 0..self.n_trees() {
            out[self.predict_tree(tree, x)] += 1.0;
        }
        let b = self.n_trees() as f32;
        for p in out {
            *p /= b;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Plain reference votes.
    fn reference_votes(forest: &Forest, x: &[f32]) -> Vec<u32> {
        let mut votes = vec![0; forest.n_classes()];
        for tree in 0..forest.n_trees() {
            votes[forest.predict_tree(tree, x)] += 1;
        }
        votes
    }

    /// A random valid forest whose trees grow each node with a probability that falls with depth.
    fn random_forest(
        rng: &mut ChaCha8Rng,
        n_trees: usize,
        n_classes: u32,
        n_features: u32,
        max_depth: u32,
    ) -> Forest {
        let mut nodes = Vec::new();
        let mut roots = Vec::new();
        for _ in 0..n_trees {
            let root = nodes.len();
            roots.push(root as u32);
            nodes.push(Node::leaf(0));
            let mut stack = vec![(root, 0u32)];
            while let Some((at, depth)) = stack.pop() {
                let split = n_features > 0
                    && depth < max_depth
                    && rng.random_bool(0.9_f64.powi(depth as i32 / 2));
                if split {
                    let left = nodes.len();
                    nodes.push(Node::leaf(0));
                    nodes.push(Node::leaf(0));
                    nodes[at] = Node::split(
                        rng.random_range(0..n_features),
                        rng.random_range(-1.0..1.0),
                        left as u32,
                    );
                    stack.push((left + 1, depth + 1));
                    stack.push((left, depth + 1));
                } else {
                    nodes[at] = Node::leaf(rng.random_range(0..n_classes));
                }
            }
        }
        Forest::from_parts(nodes, roots, n_classes as usize, n_features as usize).unwrap()
    }

    fn random_input(rng: &mut ChaCha8Rng, d: usize) -> Vec<f32> {
        (0..d).map(|_| rng.random_range(-1.2..1.2)).collect()
    }

    /// A hand-built two-tree forest on two features and three classes.
    fn small_forest() -> Forest {
        let nodes = vec![
            // tree 0: x0 <= 0.5 ? class 0 : (x1 <= 0 ? class 1 : class 2)
            Node::split(0, 0.5, 1),
            Node::leaf(0),
            Node::split(1, 0.0, 3),
            Node::leaf(1),
            Node::leaf(2),
            // tree 1: a single leaf, class 2
            Node::leaf(2),
        ];
        Forest::from_parts(nodes, vec![0, 5], 3, 2).unwrap()
    }

    #[test]
    fn node_is_twelve_bytes_and_the_walk_node_eight() {
        assert_eq!(std::mem::size_of::<Node>(), 12);
        assert_eq!(std::mem::size_of::<Packed>(), 8);
        assert_eq!(std::mem::align_of::<Packed>(), 8);
    }

    #[test]
    fn a_forest_too_wide_for_the_packed_nodes_walks_the_wide_ones_the_same() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        // Feature indices past u16: not packable.
        let wide = random_forest(&mut rng, 16, 3, 70_000, 12);
        assert!(!wide.is_packed());
        let narrow = random_forest(&mut rng, 16, 3, 20, 12);
        assert!(narrow.is_packed());
        for f in [&wide, &narrow] {
            let mut votes = vec![0; f.n_classes()];
            for _ in 0..200 {
                let x = random_input(&mut rng, f.n_features());
                f.predict_votes(&x, &mut votes);
                assert_eq!(votes, reference_votes(f, &x));
            }
        }
        // A child more than u16::MAX nodes after its parent: not packable either.
        let mut nodes = vec![Node::split(0, 0.0, 70_001)];
        nodes.extend(std::iter::repeat_n(Node::leaf(0), 70_001));
        nodes.push(Node::leaf(1));
        let far = Forest::from_parts(nodes, vec![0], 2, 1).unwrap();
        assert!(!far.is_packed());
        let mut votes = [0; 2];
        far.predict_votes(&[1.0], &mut votes);
        assert_eq!(votes, [0, 1]);
        far.predict_votes(&[-1.0], &mut votes);
        assert_eq!(votes, [1, 0]);
    }

    #[test]
    fn small_forest_predicts_by_hand() {
        let f = small_forest();
        assert_eq!(
            (f.n_trees(), f.n_nodes(), f.n_classes(), f.n_features()),
            (2, 6, 3, 2)
        );
        let mut votes = [0; 3];
        let mut p = [0.0; 3];
        f.predict_votes(&[0.5, 9.0], &mut votes);
        assert_eq!(votes, [1, 0, 1]);
        assert_eq!(
            f.predict_class(&[0.5, 9.0], &mut votes),
            0,
            "tie -> lowest class"
        );
        f.predict_proba(&[0.6, 0.0], &mut p);
        assert_eq!(p, [0.0, 0.5, 0.5]);
        f.predict_proba(&[0.6, 0.1], &mut p);
        assert_eq!(p, [0.0, 0.0, 1.0]);
        // NaN goes left.
        assert_eq!(f.predict_tree(0, &[f32::NAN, 1.0]), 0);
    }

    #[test]
    fn majority_ties_go_to_lowest_class() {
        assert_eq!(majority_class(&[3, 5, 5, 1]), 1);
        assert_eq!(majority_class(&[2, 2]), 0);
        assert_eq!(majority_class(&[0, 0, 1]), 2);
        assert_eq!(majority_class(&[]), 0);
    }

    /// A forest that keeps its nodes packed gives back the stored layout bit for bit: the
    /// same 12-byte nodes, the same file bytes (postcard, as the model file writes it) and the
    /// same JSON as the same forest holding the wide nodes; a leaf with a threshold other than
    /// +0, which the packed form could not give back, keeps the wide nodes.
    #[test]
    fn a_packed_forest_writes_back_the_stored_layout_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let packed = random_forest(&mut rng, 37, 6, 300, 40);
        assert!(packed.is_packed());
        let mut wide = packed.clone();
        let stored = wide.wide_mut().clone();
        assert!(!wide.is_packed());
        assert_eq!(packed.nodes().as_ref(), stored.as_slice());
        assert_eq!(packed, wide);
        let bytes = postcard::to_allocvec(&packed).unwrap();
        assert_eq!(bytes, postcard::to_allocvec(&wide).unwrap());
        assert_eq!(
            serde_json::to_string(&packed).unwrap(),
            serde_json::to_string(&wide).unwrap()
        );
        let back: Forest = postcard::from_bytes(&bytes).unwrap();
        assert!(back.is_packed());
        assert_eq!(postcard::to_allocvec(&back).unwrap(), bytes);
        let mut odd = stored.clone();
        let leaf = odd.iter().position(Node::is_leaf).unwrap();
        odd[leaf].threshold = -0.0;
        let odd = Forest::from_parts(odd, packed.tree_roots().to_vec(), 6, 300).unwrap();
        assert!(!odd.is_packed());
        assert_eq!(odd.nodes()[leaf].threshold.to_bits(), (-0.0f32).to_bits());
    }

    #[test]
    fn fast_walk_equals_reference_on_random_forests() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Tree counts around the lane width exercise the remainder loop.
        for (n_trees, n_classes, n_features) in [(1, 2, 3), (7, 3, 5), (8, 6, 10), (203, 6, 20)] {
            let f = random_forest(&mut rng, n_trees, n_classes, n_features, 20);
            assert!(f.is_packed());
            let mut votes = vec![0; f.n_classes()];
            let mut fast = vec![0.0; f.n_classes()];
            let mut slow = vec![0.0; f.n_classes()];
            for _ in 0..1000 {
                let x = random_input(&mut rng, f.n_features());
                f.predict_votes(&x, &mut votes);
                assert_eq!(votes, reference_votes(&f, &x));
                assert_eq!(votes.iter().sum::<u32>() as usize, n_trees);
                f.predict_proba(&x, &mut fast);
                f.predict_proba_reference(&x, &mut slow);
                assert_eq!(fast, slow);
            }
        }
    }

    #[test]
    fn serde_round_trip_and_corrupt_file_rejected() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let f = random_forest(&mut rng, 10, 4, 6, 8);
        let bytes = postcard::to_allocvec(&f).unwrap();
        let back: Forest = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(back, f);

        // The same bytes with a leaf class past n_classes must not deserialize.
        let mut bad = f.clone();
        let leaf = bad.wide_mut().iter().position(Node::is_leaf).unwrap();
        bad.wide_mut()[leaf].child = 4;
        let bytes = postcard::to_allocvec(&bad).unwrap();
        // (postcard reports every custom error as one opaque variant)
        assert!(postcard::from_bytes::<Forest>(&bytes).is_err());
    }

    #[test]
    fn validate_rejects_each_corruption() {
        let good = small_forest();
        assert_eq!(good.validate(), Ok(()));
        let corrupt = |edit: &dyn Fn(&mut Forest)| {
            let mut f = good.clone();
            edit(&mut f);
            f.validate().unwrap_err()
        };
        assert_eq!(corrupt(&|f| f.tree_roots.clear()), ForestError::NoTrees);
        assert_eq!(corrupt(&|f| f.n_classes = 0), ForestError::NoClasses);
        assert!(matches!(
            corrupt(&|f| f.tree_roots[0] = 1),
            ForestError::FirstRootNotZero { root: 1 }
        ));
        assert!(matches!(
            corrupt(&|f| f.tree_roots = vec![0, 0]),
            ForestError::RootsNotIncreasing { tree: 1, .. }
        ));
        assert!(matches!(
            corrupt(&|f| f.tree_roots[1] = 6),
            ForestError::RootOutOfRange {
                tree: 1,
                root: 6,
                ..
            }
        ));
        // A child pointing back at its parent would loop: rejected.
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[2].child = 2),
            ForestError::ChildNotAfterParent { node: 2, left: 2 }
        ));
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[2].child = 0),
            ForestError::ChildNotAfterParent { node: 2, left: 0 }
        ));
        // Children in the next tree, or past the end.
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[2].child = 4),
            ForestError::ChildOutsideTree {
                node: 2,
                left: 4,
                tree_start: 0,
                tree_end: 5
            }
        ));
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[2].child = u32::MAX - 1),
            ForestError::ChildOutsideTree { .. }
        ));
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[0].feature = 2),
            ForestError::FeatureOutOfRange {
                node: 0,
                feature: 2,
                n_features: 2
            }
        ));
        assert!(matches!(
            corrupt(&|f| f.n_features = 1),
            ForestError::FeatureOutOfRange {
                node: 2,
                feature: 1,
                n_features: 1
            }
        ));
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[0].threshold = f32::NAN),
            ForestError::NonFiniteThreshold { node: 0, .. }
        ));
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[4].child = 3),
            ForestError::ClassOutOfRange {
                node: 4,
                class: 3,
                n_classes: 3
            }
        ));
        assert!(matches!(
            corrupt(&|f| f.wide_mut()[5].child = u32::MAX),
            ForestError::ClassOutOfRange { node: 5, .. }
        ));
        // from_parts validates too.
        assert!(Forest::from_parts(vec![Node::leaf(3)], vec![0], 3, 1).is_err());
        assert!(Forest::from_parts(vec![], vec![], 3, 1).is_err());
    }

    /// If `f` validates, every prediction runs, without panicking, to `n_trees` votes.
    fn check_garbage(f: &Forest, x_seed: u64) -> Result<(), TestCaseError> {
        let valid = f.validate();
        let parts = Forest::from_parts(
            f.nodes().into_owned(),
            f.tree_roots.clone(),
            f.n_classes(),
            f.n_features(),
        );
        prop_assert_eq!(valid.is_ok(), parts.is_ok());
        let bytes = postcard::to_allocvec(f).unwrap();
        prop_assert_eq!(
            valid.is_ok(),
            postcard::from_bytes::<Forest>(&bytes).is_ok()
        );
        if let Ok(packed) = &parts {
            // The forest as given (wide walk) and as built (packed walk, when it fits).
            for f in [f, packed] {
                let mut rng = ChaCha8Rng::seed_from_u64(x_seed);
                let mut votes = vec![0; f.n_classes()];
                let mut p = vec![0.0; f.n_classes()];
                for _ in 0..8 {
                    let x = random_input(&mut rng, f.n_features());
                    f.predict_votes(&x, &mut votes);
                    prop_assert_eq!(votes.iter().sum::<u32>() as usize, f.n_trees());
                    prop_assert_eq!(&votes, &reference_votes(f, &x));
                    f.predict_proba(&x, &mut p);
                }
            }
        }
        Ok(())
    }

    /// Nodes whose fields are mostly, but not always, in range, children mostly just after
    /// their parent, so that garbage is valid often enough to be predicted with.
    fn garbage_nodes() -> impl Strategy<Value = Vec<Node>> {
        let node = (
            any::<bool>(),
            prop_oneof![12 => 0u32..4, 1 => any::<u32>()],
            prop_oneof![12 => -2.0f32..2.0, 1 => any::<f32>()],
            prop_oneof![12 => 1u32..3, 1 => any::<u32>()],
        );
        prop::collection::vec(node, 0..16).prop_map(|raw| {
            let len = raw.len();
            raw.into_iter()
                .enumerate()
                .map(|(i, (leaf, value, threshold, offset))| {
                    // Mostly leaves near the end, where children would fall off.
                    if leaf || (i + 3 >= len && offset < 3) {
                        Node {
                            feature: LEAF,
                            threshold,
                            child: value,
                        }
                    } else {
                        Node {
                            feature: value,
                            threshold,
                            child: if offset < 3 {
                                i as u32 + offset
                            } else {
                                offset
                            },
                        }
                    }
                })
                .collect()
        })
    }

    proptest! {
        #[test]
        fn garbage_forests_fail_validate_or_predict(
            nodes in garbage_nodes(),
            tree_roots in prop_oneof![
                3 => Just(vec![0]),
                2 => prop::collection::btree_set(1u32..16, 0..4)
                    .prop_map(|s| std::iter::once(0).chain(s).collect()),
                1 => prop::collection::vec(0u32..16, 0..5),
            ],
            n_classes in prop_oneof![8 => 4u32..6, 1 => 0u32..4],
            n_features in prop_oneof![8 => 4u32..6, 1 => 0u32..4],
            x_seed in any::<u64>(),
        ) {
            let f = Forest { nodes: Nodes::Wide(nodes), tree_roots, n_classes, n_features };
            check_garbage(&f, x_seed)?;
        }

        #[test]
        fn corrupted_valid_forests_fail_validate_or_predict(
            seed in any::<u64>(),
            edits in prop::collection::vec((any::<prop::sample::Index>(), 0u8..6, any::<u32>()), 1..4),
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut f = random_forest(&mut rng, 9, 3, 4, 6);
            for (at, field, value) in edits {
                let i = at.index(f.n_nodes());
                match field {
                    0 => f.wide_mut()[i].feature = value % 6,
                    1 => f.wide_mut()[i].child = value % (f.n_nodes() as u32 + 2),
                    2 => f.wide_mut()[i].child = value,
                    3 => f.wide_mut()[i].threshold = f32::from_bits(value),
                    4 => { let t = at.index(f.tree_roots.len()); f.tree_roots[t] = value % (f.n_nodes() as u32 + 1) }
                    _ => f.n_features = value % 5,
                }
            }
            // The edits bypassed the constructors: the forest as given walks its wide nodes
            // (check_garbage builds the packed one).
            check_garbage(&f, seed)?;
        }
    }
}

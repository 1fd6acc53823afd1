//! The cuts of [`Topology::Split`](crate::Topology::Split): a split node holds a direction
//! `v` (unit length, metric coordinates), a threshold `c` and an overlap half-width `o > 0`.
//! With `s(z) = vᵀz − c`:
//! - **hard routing** (one comparison per level, `O(depth · d_x)` in all): left if `s < 0`;
//! - **overlap**: the left child learns where `s < o`, the right child where `s > −o`;
//! - **gate weights**: with `t = clamp((s + o)/(2o), 0, 1)`, the right child's weight is the
//!   smoothstep `g(t) = 3t² − 2t³` and the left child's `1 − g`. `g` is `C¹`: it and its
//!   derivative `g'(s) = 3t(1 − t)/o` are continuous, and `g` is 0 or 1 outside the overlap.
//!
//! A leaf's weight at `z` is the product of the gates on its path from the root, so the
//! weights of all leaves sum to one and each is continuously differentiable in `z`. The
//! leaves with a positive weight are exactly the leaves whose overlap-widened region contains
//! `z`; [`Lsogp::visit_leaves`] enumerates them without a stack (parent links), so a query
//! allocates nothing however deep the tree.

use super::{Lsogp, NodeKind, NO_PARENT};
use crate::linalg::dot;

/// A cut (see the module docs); its direction is row `index` of `Lsogp::gate_dir`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Gate {
    /// Left child node (`s < 0`).
    pub left: u32,
    /// Right child node (`s ≥ 0`).
    pub right: u32,
    /// `c`.
    pub threshold: f64,
    /// `o > 0`.
    pub half_width: f64,
}

/// `s = vᵀz − c`: the one formula every routing, overlap and weight decision uses, so they
/// agree bit for bit.
#[inline]
pub(crate) fn offset(dir: &[f64], threshold: f64, z: &[f64]) -> f64 {
    dot(dir, z) - threshold
}

/// Whether a point at offset `s` belongs to side `side` (0 left, 1 right) of a cut with
/// half-width `o`, overlap included.
#[inline]
pub(crate) fn on_side(side: usize, s: f64, o: f64) -> bool {
    if side == 0 {
        s < o
    } else {
        s > -o
    }
}

/// The right child's gate weight `g` and its derivative `dg/ds` at offset `s`.
#[inline]
pub(crate) fn smoothstep(s: f64, o: f64) -> (f64, f64) {
    let t = (s + o) / (2.0 * o);
    if t <= 0.0 {
        (0.0, 0.0)
    } else if t >= 1.0 {
        (1.0, 0.0)
    } else {
        (t * t * (3.0 - 2.0 * t), 3.0 * t * (1.0 - t) / o)
    }
}

impl Lsogp {
    /// Direction of gate `g`.
    #[inline]
    pub(crate) fn gate_dir(&self, g: usize) -> &[f64] {
        let dx = self.input_dim();
        &self.gate_dir[g * dx..(g + 1) * dx]
    }

    /// `s` of gate `g` at `z`.
    #[inline]
    pub(crate) fn gate_offset(&self, g: usize, z: &[f64]) -> f64 {
        offset(self.gate_dir(g), self.gates[g].threshold, z)
    }

    /// Hard routing from `node` down to a leaf node (`s < 0` goes left).
    #[inline]
    pub(crate) fn route_hard(&self, zq: &[f64], mut node: usize) -> usize {
        while let NodeKind::Gate(g) = self.nodes[node].kind {
            let g = g as usize;
            let gate = self.gates[g];
            node = if self.gate_offset(g, zq) < 0.0 {
                gate.left
            } else {
                gate.right
            } as usize;
        }
        node
    }

    /// Call `f(leaf node)` for every leaf whose overlap-widened region contains `zq` (every
    /// leaf with a positive gate weight, and at least one), left before right. Stackless:
    /// it walks back up by parent links, recomputing one offset per step up.
    pub(crate) fn visit_leaves(&self, zq: &[f64], mut f: impl FnMut(usize)) {
        let mut node = 0usize;
        'down: loop {
            while let NodeKind::Gate(g) = self.nodes[node].kind {
                let g = g as usize;
                let gate = self.gates[g];
                node = if on_side(0, self.gate_offset(g, zq), gate.half_width) {
                    gate.left
                } else {
                    gate.right
                } as usize;
            }
            f(node);
            loop {
                let parent = self.nodes[node].parent;
                if parent == NO_PARENT {
                    return;
                }
                let NodeKind::Gate(g) = self.nodes[parent as usize].kind else {
                    return;
                };
                let g = g as usize;
                let gate = self.gates[g];
                if node == gate.left as usize
                    && on_side(1, self.gate_offset(g, zq), gate.half_width)
                {
                    node = gate.right as usize;
                    continue 'down;
                }
                node = parent as usize;
            }
        }
    }

    /// The gate weight of `leaf_node` at `zq`: the product of the gates on its path. With
    /// `grad`, also its gradient in metric coordinates (product rule, `O(depth · d_x)`).
    pub(crate) fn path_weight(
        &self,
        leaf_node: usize,
        zq: &[f64],
        grad: Option<&mut [f64]>,
    ) -> f64 {
        let mut w = 1.0;
        let mut node = leaf_node;
        match grad {
            None => {
                while let Some((g, right)) = self.gate_above(node) {
                    let gate = self.gates[g];
                    let (gr, _) = smoothstep(self.gate_offset(g, zq), gate.half_width);
                    w *= if right { gr } else { 1.0 - gr };
                    node = self.nodes[node].parent as usize;
                }
            }
            Some(gw) => {
                gw.fill(0.0);
                while let Some((g, right)) = self.gate_above(node) {
                    let gate = self.gates[g];
                    let (gr, dgr) = smoothstep(self.gate_offset(g, zq), gate.half_width);
                    let (gs, dgs) = if right { (gr, dgr) } else { (1.0 - gr, -dgr) };
                    // (w, ∇w) ← (w·g, ∇w·g + w·g'·v)
                    for (a, &v) in gw.iter_mut().zip(self.gate_dir(g)) {
                        *a = *a * gs + w * dgs * v;
                    }
                    w *= gs;
                    node = self.nodes[node].parent as usize;
                }
            }
        }
        w
    }

    /// The gate directly above `node` and whether `node` is its right child.
    #[inline]
    fn gate_above(&self, node: usize) -> Option<(usize, bool)> {
        let parent = self.nodes[node].parent;
        if parent == NO_PARENT {
            return None;
        }
        match self.nodes[parent as usize].kind {
            NodeKind::Gate(g) => Some((g as usize, self.gates[g as usize].right as usize == node)),
            _ => None,
        }
    }
}

//! Copy-on-write leaves: how the tree holds its local models so that a copy of the whole model
//! (a snapshot's) costs one pointer per leaf, not the leaves' matrices.
//!
//! A [`Leaf`] is a shared pointer to a [`Sogp`]. Reading it is a dereference. Writing it
//! through `&mut` goes through [`std::sync::Arc::make_mut`]: while no copy of the model
//! shares the leaf that is a check of the reference count and nothing more; while one does
//! (a snapshot being encoded on another thread), the first write clones the leaf once, and
//! the copy keeps the state it had when it was taken. So [`Clone`] on [`crate::Lsogp`] is
//! `O(leaves + nodes · d_x)` whatever the model's size, and a snapshot never stalls the
//! learning thread by the model's size; the leaves learned while it is written are cloned
//! one at a time, each at its first write. The exception is a write to every leaf at once
//! while a copy is held (a model-wide back-to-prior step of `Forgetting::Auto`,
//! `reserve_leaves`): it clones every shared leaf in that one call.

use std::ops::{Deref, DerefMut};
use std::sync::Arc;

use crate::sogp::Sogp;

/// A local model as the tree holds it (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Leaf(Arc<Sogp>);

impl Leaf {
    /// The leaf emptied for reuse (its buffers kept, see [`Sogp::clear`]), unless a copy of
    /// the model still shares it: then `None`, and the copy frees it when it is dropped.
    pub(crate) fn into_spare(mut self) -> Option<Self> {
        Arc::get_mut(&mut self.0)?.clear();
        Some(self)
    }
}

impl From<Sogp> for Leaf {
    fn from(s: Sogp) -> Self {
        Self(Arc::new(s))
    }
}

impl Deref for Leaf {
    type Target = Sogp;

    #[inline]
    fn deref(&self) -> &Sogp {
        &self.0
    }
}

impl DerefMut for Leaf {
    /// The leaf for writing: cloned first if a copy of the model shares it.
    #[inline]
    fn deref_mut(&mut self) -> &mut Sogp {
        Arc::make_mut(&mut self.0)
    }
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn a_write_after_a_copy_leaves_the_copy_as_it_was() {
        let mut a = Leaf::from(Sogp::empty(2, 1, 1, 9));
        let b = a.clone();
        a.r = 0; // a write: `a` is cloned, `b` keeps the original
        a.cap_limit = 5;
        assert_eq!(b.cap_limit, 9);
        assert_eq!(a.cap_limit, 5);
        // The copy is now the only owner of the original.
        assert_eq!(b.into_spare().map(|l| l.cap_limit), Some(9));
        let c = a.clone();
        assert!(a.into_spare().is_none(), "shared with c");
        drop(c);
    }
}

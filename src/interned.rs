//! Read-only tables shared by every actor that builds the same one.
//!
//! The actors of one stage often run the same rig and model. Their solvers' bases and their
//! samplers' source frames are then equal, and a thread that ticks a hundred actors scanned a
//! hundred copies of them every tick. A [`Registry`] hands out one `Arc` per distinct value
//! among those alive; it is taken when an actor is made, never on the synthesis thread.

use std::sync::{Arc, Mutex, Weak};

/// The values alive of one kind, held weakly: a value is dropped with its last user.
pub(crate) struct Registry<T>(Mutex<Vec<Weak<T>>>);

impl<T> Registry<T> {
    /// An empty registry, for a `static`.
    pub(crate) const fn new() -> Self {
        Registry(Mutex::new(Vec::new()))
    }

    /// The value alive for which `same(alive, &value)` holds, or `value` itself, now shared.
    pub(crate) fn share(&self, value: T, same: impl Fn(&T, &T) -> bool) -> Arc<T> {
        let mut alive = self.0.lock().unwrap_or_else(|e| e.into_inner());
        alive.retain(|w| w.strong_count() > 0);
        if let Some(a) = alive
            .iter()
            .filter_map(Weak::upgrade)
            .find(|a| same(a, &value))
        {
            return a;
        }
        let a = Arc::new(value);
        alive.push(Arc::downgrade(&a));
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_values_alive_are_one_and_a_dropped_one_is_made_again() {
        static R: Registry<Vec<u8>> = Registry::new();
        let a = R.share(vec![1, 2], |x, y| x == y);
        let b = R.share(vec![1, 2], |x, y| x == y);
        let c = R.share(vec![3], |x, y| x == y);
        assert!(Arc::ptr_eq(&a, &b) && !Arc::ptr_eq(&a, &c));
        let weak = Arc::downgrade(&a);
        drop((a, b));
        assert_eq!(weak.strong_count(), 0);
        let d = R.share(vec![1, 2], |x, y| x == y);
        assert_eq!(*d, vec![1, 2]);
        assert_eq!(R.0.lock().unwrap().len(), 2, "the dead entry was pruned");
    }
}

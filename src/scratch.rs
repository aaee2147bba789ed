//! A scratch buffer whose clone keeps its capacity.

/// A `Vec` used as preallocated scratch (cleared and refilled per frame). `Vec::clone` gives a
/// vector only as large as its contents, so a cloned solver or sampler would allocate on its
/// first frames; this one's clone reserves the same capacity, so a clone allocates nothing
/// per frame either.
#[derive(Debug, Default, PartialEq)]
pub(crate) struct Scratch<T>(pub(crate) Vec<T>);

impl<T> Scratch<T> {
    /// Empty, with room for `n` items.
    pub(crate) fn with_capacity(n: usize) -> Self {
        Scratch(Vec::with_capacity(n))
    }
}

impl<T: Clone> Clone for Scratch<T> {
    fn clone(&self) -> Self {
        let mut v = Vec::with_capacity(self.0.capacity());
        v.extend_from_slice(&self.0);
        Scratch(v)
    }
}

impl<T> std::ops::Deref for Scratch<T> {
    type Target = Vec<T>;
    fn deref(&self) -> &Vec<T> {
        &self.0
    }
}

impl<T> std::ops::DerefMut for Scratch<T> {
    fn deref_mut(&mut self) -> &mut Vec<T> {
        &mut self.0
    }
}

impl<'a, T> IntoIterator for &'a Scratch<T> {
    type Item = &'a T;
    type IntoIter = std::slice::Iter<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.0.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clone_keeps_the_capacity_and_the_contents() {
        let mut s = Scratch::with_capacity(40);
        s.extend_from_slice(&[1u32, 2, 3]);
        let c = s.clone();
        assert_eq!(c.0, vec![1, 2, 3]);
        assert!(c.capacity() >= 40);
        assert!(vec![1u32, 2, 3].clone().capacity() < 40);
    }
}

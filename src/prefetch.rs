//! Cache prefetch hints for the per-frame path (no effect on results).

/// Prefetches every cache line of `v` (a hint: no effect on results).
pub(crate) fn prefetch_slice<T>(v: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let p = v.as_ptr() as *const i8;
        let bytes = std::mem::size_of_val(v);
        let mut o = 0;
        while o < bytes {
            // SAFETY: a prefetch is a hint that never faults; the address is inside `v`.
            unsafe { _mm_prefetch(p.add(o), _MM_HINT_T0) };
            o += 64;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = v;
}

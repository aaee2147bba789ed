//! A response curve file (x,y lines): any text gives a monotone curve or an error naming the
//! line; a curve that parses stays within its points' range and keeps its direction.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(c) = expressd::live::response::Curve::parse(text) else {
        return;
    };
    let (lo, hi) = (c.eval(f64::NEG_INFINITY), c.eval(f64::INFINITY));
    let (min, max) = (lo.min(hi), lo.max(hi));
    let mut last = lo;
    for k in -10..=110 {
        let v = c.eval(k as f64 / 100.0);
        assert!(v >= min - 1e-9 * (1.0 + min.abs()) && v <= max + 1e-9 * (1.0 + max.abs()));
        assert!((v - last) * (hi - lo) >= -1e-9 * (1.0 + v.abs()), "turned");
        last = v;
    }
});

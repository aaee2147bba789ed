//! C3D files: any bytes give a take (possibly partial, with warnings) or an error.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(c) = expressd::formats::c3d::read(data) {
        let t = &c.take;
        assert_eq!(t.data.len(), t.frames() * t.markers() * 3);
    }
});

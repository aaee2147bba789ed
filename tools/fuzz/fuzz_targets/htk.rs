//! HTK label files and master label files.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = expressd::formats::htk::parse_lab_str(text);
        let _ = expressd::formats::htk::parse_mlf_str(text);
    }
});

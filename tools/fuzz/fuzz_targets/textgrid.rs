//! Alignment files as read from disk: byte-order marks and encodings, then TextGrid (long and
//! short) or HTK, whichever the text is.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = expressd::formats::parse_alignment(data);
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = expressd::formats::textgrid::parse_str(text);
    }
});

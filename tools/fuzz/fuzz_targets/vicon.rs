//! A Vicon DataStream byte stream as the TCP client reads it: packets framed by their length,
//! fed in order to one decoder (statics, then dynamics), until the framing fails.
#![no_main]
use expressd::live::vicon::{decode_set, packet_len, Decoder};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut d = Decoder::new();
    let mut rest = data;
    while let Ok(Some(n)) = packet_len(rest) {
        let _ = d.feed(&rest[..n]);
        let _ = decode_set(&rest[8..n]);
        rest = &rest[n..];
    }
});

//! MKF1 frames and MKD1 descriptions, as datagrams arrive: any bytes give a frame or a
//! rejection, never a panic, and a decoded frame's positions fit its marker count.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut xyz = [0f32; 3 * 256];
    if let Ok(h) = expressd::live::mkf1::decode_frame(data, &mut xyz) {
        assert!(h.marker_count <= 256);
    }
    let _ = expressd::live::mkf1::decode_description(data);
});

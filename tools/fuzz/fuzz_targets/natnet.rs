//! NatNet FrameOfData and server-info packets, for every protocol version the decoder knows.
#![no_main]
use expressd::live::natnet::{decode_frame, decode_server_info, Version};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // The first byte picks the version the rest is read as.
    let Some((&v, rest)) = data.split_first() else {
        return;
    };
    let versions = [(2, 9), (3, 0), (3, 1), (4, 0), (4, 1)];
    let (major, minor) = versions[v as usize % versions.len()];
    let _ = decode_frame(rest, Version(major, minor));
    let _ = decode_server_info(rest);
});

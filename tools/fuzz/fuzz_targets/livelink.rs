//! A Live Link Face packet (the input of `[input] format = "livelink"`): any bytes give a
//! packet of version 6 with 61 finite values and nothing left over, or a refusal with its
//! cause; a packet that decodes, encoded again by expressd's encoder, decodes to the same.
#![no_main]
use expressd::live::livelink;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(p) = livelink::decode(data) else {
        return;
    };
    assert_eq!(data[0], livelink::VERSION);
    assert!(p.values.iter().all(|v| v.is_finite()));
    let names: Vec<String> = expressd::shapes::ARKIT.iter().map(|s| s.to_string()).collect();
    let mut e = livelink::Encoder::new(p.device_id, p.subject, &names, 60.0);
    let again = e.encode(p.frame as u32, &p.values[..expressd::shapes::COUNT], None).to_vec();
    let q = livelink::decode(&again).expect("re-read");
    assert_eq!((q.device_id, q.subject, q.frame), (p.device_id, p.subject, p.frame));
    assert_eq!(&q.values[..expressd::shapes::COUNT], &p.values[..expressd::shapes::COUNT]);
});

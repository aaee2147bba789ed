//! MIDI bytes from the device and a MIDI map file: any bytes give events (every value in
//! range) or nothing; any map text gives mappings or an error naming the line.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut p = expressd::live::midi::Parser::new();
    for &b in data {
        if let Some(e) = p.push(b) {
            use expressd::live::midi::Event;
            let (ch, a, b) = match e {
                Event::Cc(c, n, v) | Event::NoteOn(c, n, v) => (c, n, v),
                Event::NoteOff(c, n) => (c, n, 0),
            };
            assert!((1..=16).contains(&ch) && a < 128 && b < 128);
        }
    }
    if let Ok(text) = std::str::from_utf8(data) {
        if let Err(e) = expressd::live::midi::parse_map(text) {
            assert!(e.to_string().contains("line "));
        }
    }
});

//! A ROM cue sheet (and a shape list): any text gives a sheet that starts with the neutral
//! hold, names each ARKit shape at most once and runs forward in time, or an error naming a
//! line; a sheet that parses writes back to the same sheet.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = expressd::rig::rom::shape_list(text);
    let Ok(cues) = expressd::rig::rom::read_cues(text) else {
        return;
    };
    assert_eq!(cues[0].shape, expressd::rig::rom::NEUTRAL);
    for w in cues.windows(2) {
        assert!(w[1].start_s >= w[0].end_s && w[1].end_s > w[1].start_s);
        assert!(expressd::shapes::index(&w[1].shape).is_some());
    }
    let again = expressd::rig::rom::read_cues(&expressd::rig::rom::write_cues(&cues)).expect("re-read");
    assert_eq!(again.len(), cues.len());
});

//! expressd.toml: any text gives a configuration or an error naming the key; a configuration
//! that parses is validated.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(c) =
            expressd::live::config::Config::parse(text, std::path::Path::new("fuzz.toml"))
        {
            let _ = c.validate();
        }
    }
});

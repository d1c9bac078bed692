//! Scene JSON: `scene::parse` (serde with field paths, then the validation of every field).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Err(e) = hairbake::scene::parse(text, "fuzz.json") {
            assert!(!e.to_string().is_empty());
        }
    }
});

//! Cem Yuksel `.hair` files: `strands::cyhair::parse`, then the strands it returns.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(file) = hairbake::strands::cyhair::parse(data, 0.01, 1 << 20) {
        let hair = &file.hair;
        assert_eq!(hair.starts.len(), hair.n_strands() + 1);
        assert_eq!(hair.points.len(), hair.widths.len());
        for s in 0..hair.n_strands() {
            let _ = hair.range(s);
        }
    }
});

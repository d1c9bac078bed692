//! Strand files: Cem Yuksel `.hair` (`strands::cyhair::parse`) and XGen `.xpd`
//! (`strands::xgen::parse`), each given the same bytes, then the strands they return.
#![no_main]

fn check(hair: &hairbake::strands::Hair) {
    assert_eq!(hair.starts.len(), hair.n_strands() + 1);
    assert_eq!(hair.points.len(), hair.widths.len());
    for s in 0..hair.n_strands() {
        let _ = hair.range(s);
    }
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Ok(file) = hairbake::strands::cyhair::parse(data, 0.01, 1 << 20) {
        check(&file.hair);
    }
    if let Ok(file) = hairbake::strands::xgen::parse(data, 1 << 20) {
        check(&file.hair);
        assert!(file.hair.points.iter().all(|p| p.is_finite()));
        assert!(file.hair.widths.iter().all(|w| w.is_finite() && *w >= 0.0));
    }
});

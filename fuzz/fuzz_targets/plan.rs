//! Plan cache files (`render --bake F` keeps `F.plan`): `plan::cache::decode` under the key the
//! bytes carry, as they come and with their trailing checksum made right (so the fuzzer reaches
//! the checks behind it); what decodes encodes back to the same bytes.
#![no_main]
#[path = "checksum.rs"]
mod checksum;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let fixed = checksum::made_right(data);
    for bytes in [data, &fixed[..]] {
        let mut key = [0u8; 32];
        if bytes.len() >= 40 {
            key.copy_from_slice(&bytes[8..40]);
        }
        if let Ok((plan, maps)) = hairbake::plan::cache::decode(bytes, &key) {
            assert!(maps.diffuse.texels.iter().chain(&maps.specular.texels).all(|t| t.is_finite()));
            assert!((1..=256).contains(&plan.chosen.normals));
            assert_eq!(hairbake::plan::cache::encode(&key, &plan, &maps), bytes, "a decoded file encodes back to its bytes");
        }
    }
});

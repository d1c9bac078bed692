//! Bake files: `bake::file::decode`, on the bytes as they come and with their trailing checksum
//! made right (so the fuzzer reaches the checks behind it); what decodes encodes back to a file
//! that decodes to the same bake.
#![no_main]
#[path = "checksum.rs"]
mod checksum;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let fixed = checksum::made_right(data);
    for bytes in [data, &fixed[..]] {
        if let Ok(bake) = hairbake::bake::file::decode(bytes, None) {
            let again = hairbake::bake::file::encode(&bake);
            let back = hairbake::bake::file::decode(&again, None).expect("an encoded bake decodes");
            assert_eq!((back.positions.len(), back.starts.clone(), back.skin.len()), (bake.positions.len(), bake.starts.clone(), bake.skin.len()));
        }
    }
});

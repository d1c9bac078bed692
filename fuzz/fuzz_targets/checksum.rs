//! For the targets of checksummed formats: the bytes with their trailing 32-byte BLAKE3 checksum
//! made right, so that the fuzzer reaches the checks behind it.
pub fn made_right(data: &[u8]) -> Vec<u8> {
    let mut fixed = data.to_vec();
    if fixed.len() >= 32 {
        let body = fixed.len() - 32;
        let sum = *blake3::hash(&fixed[..body]).as_bytes();
        fixed[body..].copy_from_slice(&sum);
    }
    fixed
}

//! Keeping the environment half of a plan between sessions: the probes and the prefilter cost
//! more than half a second on the default scene and depend only on `EnvironmentInputs`, so a
//! re-shade of the same environment takes them from a cache. `Memory` is the service's (a few
//! entries, least recently used out); the CLI keeps one entry in a file beside the bake, in the
//! bytes of `encode` (I/O stays with the caller).
//!
//! File layout (little-endian): `MAGIC`, the 32-byte key, the plan's numbers, the prefilter's
//! parameters, the two cube maps' texels (f32 RGB, borders included), then the BLAKE3 hash of
//! everything before it.

use super::{EnvironmentPlan, Trial};
use crate::environment::cube::CubeMap;
use crate::environment::prefilter::{Params, Prefiltered};
use glam::Vec3;
use std::sync::Mutex;

/// The BLAKE3 hash of an environment half's inputs (`EnvironmentInputs::key`).
pub type Key = [u8; 32];

/// The version of the key and the file layout; raise it when the planner's choices change, so
/// that older entries miss.
pub const VERSION: u32 = 2;

const MAGIC: &[u8; 8] = b"HBPLAN\0\x02";

/// The largest cube face side a cache file may claim (the planner's largest is 128).
const MAX_FACE: u64 = 1024;

/// The largest K a file may hold (a scene's is at most 256).
const MAX_NORMALS: u32 = 256;

/// The most entries a file may list as tried (the planner tries at most 4 x 7).
const MAX_TRIALS: u32 = 64;

/// Where environment plans are kept. `get` of a key `put` before returns what was put.
pub trait Cache: Sync {
    fn get(&self, key: &Key) -> Option<(EnvironmentPlan, Prefiltered)>;
    fn put(&self, key: &Key, plan: &EnvironmentPlan, env: &Prefiltered);
    /// Whether it keeps anything (else the key need not be computed).
    fn enabled(&self) -> bool {
        true
    }
}

/// No cache: every plan is made afresh.
pub struct None;

impl Cache for None {
    fn get(&self, _: &Key) -> Option<(EnvironmentPlan, Prefiltered)> {
        Option::None
    }
    fn put(&self, _: &Key, _: &EnvironmentPlan, _: &Prefiltered) {}
    fn enabled(&self) -> bool {
        false
    }
}

/// The last `capacity` environment plans used, in memory (the most recently used last).
pub struct Memory {
    capacity: usize,
    entries: Mutex<Vec<(Key, EnvironmentPlan, Prefiltered)>>,
}

impl Memory {
    pub fn new(capacity: usize) -> Self {
        Memory { capacity, entries: Mutex::new(Vec::new()) }
    }

    /// The entries held.
    pub fn len(&self) -> usize {
        self.entries.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Cache for Memory {
    fn get(&self, key: &Key) -> Option<(EnvironmentPlan, Prefiltered)> {
        let mut entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        let i = entries.iter().position(|e| &e.0 == key)?;
        let entry = entries.remove(i);
        let found = (entry.1.clone(), entry.2.clone());
        entries.push(entry);
        Some(found)
    }

    fn put(&self, key: &Key, plan: &EnvironmentPlan, env: &Prefiltered) {
        if self.capacity == 0 {
            return;
        }
        let mut entries = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        entries.retain(|e| &e.0 != key);
        if entries.len() >= self.capacity {
            entries.remove(0);
        }
        entries.push((*key, plan.clone(), env.clone()));
    }
}

/// Why a cache file was not used.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("not a hairbake plan cache (or of another version)")]
    Magic,
    #[error("made for other inputs")]
    OtherKey,
    #[error("truncated")]
    Truncated,
    #[error("checksum mismatch (corrupt)")]
    Checksum,
    #[error("{0}")]
    Invalid(String),
}

/// The bytes of a cache file holding `plan` and `env` under `key`.
pub fn encode(key: &Key, plan: &EnvironmentPlan, env: &Prefiltered) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(key);
    let f64s = |out: &mut Vec<u8>, v: f64| out.extend_from_slice(&v.to_le_bytes());
    let u64s = |out: &mut Vec<u8>, v: u64| out.extend_from_slice(&v.to_le_bytes());
    let trial = |out: &mut Vec<u8>, t: &Trial| {
        out.extend_from_slice(&t.normals.to_le_bytes());
        u64s(out, t.sizes.0 as u64);
        u64s(out, t.sizes.1 as u64);
        f64s(out, t.error);
    };
    f64s(&mut out, plan.probe_seconds);
    f64s(&mut out, plan.specular_share);
    out.push(u8::from(plan.specular));
    trial(&mut out, &plan.chosen);
    f64s(&mut out, plan.prefilter_seconds);
    out.extend_from_slice(&(plan.evaluated.len() as u32).to_le_bytes());
    for t in &plan.evaluated {
        trial(&mut out, t);
    }
    u64s(&mut out, env.params.diffuse_size as u64);
    u64s(&mut out, env.params.specular_size as u64);
    out.extend_from_slice(&env.params.exponent.to_le_bytes());
    for map in [&env.diffuse, &env.specular] {
        u64s(&mut out, map.size as u64);
        for t in &map.texels {
            for c in t.to_array() {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    let sum = blake3::hash(&out);
    out.extend_from_slice(sum.as_bytes());
    out
}

/// Reads bytes front to back.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], DecodeError> {
        if self.bytes.len() < n {
            return Err(DecodeError::Truncated);
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }
    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }
    fn f32(&mut self) -> Result<f32, DecodeError> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn f64(&mut self) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }
    /// A cube face side in [1, MAX_FACE].
    fn face(&mut self, what: &str) -> Result<usize, DecodeError> {
        let s = self.u64()?;
        if s == 0 || s > MAX_FACE {
            return Err(DecodeError::Invalid(format!("{what} face size {s} is outside 1..={MAX_FACE}")));
        }
        Ok(s as usize)
    }
    fn trial(&mut self) -> Result<Trial, DecodeError> {
        let normals = self.u32()?;
        if !(1..=MAX_NORMALS).contains(&normals) {
            return Err(DecodeError::Invalid(format!("K = {normals} is outside 1..={MAX_NORMALS}")));
        }
        let sizes = (self.face("a trial's diffuse")?, self.face("a trial's specular")?);
        Ok(Trial { normals, sizes, error: self.finite("a trial's error")? })
    }
    fn finite(&mut self, what: &str) -> Result<f64, DecodeError> {
        let v = self.f64()?;
        if !v.is_finite() || v < 0.0 {
            return Err(DecodeError::Invalid(format!("{what} is {v} (not finite and non-negative)")));
        }
        Ok(v)
    }
}

/// The plan and maps of a cache file, if it was written by `encode` under `key` and is intact.
pub fn decode(bytes: &[u8], key: &Key) -> Result<(EnvironmentPlan, Prefiltered), DecodeError> {
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        return Err(DecodeError::Magic);
    }
    if bytes.len() < MAGIC.len() + 32 + 32 {
        return Err(DecodeError::Truncated);
    }
    if &bytes[MAGIC.len()..MAGIC.len() + 32] != key {
        return Err(DecodeError::OtherKey);
    }
    let body_end = bytes.len() - 32;
    if blake3::hash(&bytes[..body_end]).as_bytes() != &bytes[body_end..] {
        return Err(DecodeError::Checksum);
    }
    let mut r = Reader { bytes: &bytes[MAGIC.len() + 32..body_end] };
    let probe_seconds = r.finite("the probes' time")?;
    let specular_share = r.finite("the specular share")?;
    let specular = match r.u8()? {
        0 => false,
        1 => true,
        b => return Err(DecodeError::Invalid(format!("specular flag {b}"))),
    };
    let chosen = r.trial()?;
    let prefilter_seconds = r.finite("the prefilter's cost")?;
    let n = r.u32()?;
    if n > MAX_TRIALS {
        return Err(DecodeError::Invalid(format!("{n} trials (at most {MAX_TRIALS})")));
    }
    let evaluated = (0..n).map(|_| r.trial()).collect::<Result<Vec<_>, _>>()?;
    let params = Params { diffuse_size: r.face("the diffuse")?, specular_size: r.face("the specular")?, exponent: r.f32()? };
    if !(params.exponent.is_finite() && params.exponent > 0.0) {
        return Err(DecodeError::Invalid(format!("the exponent is {}", params.exponent)));
    }
    if chosen.sizes != (params.diffuse_size, params.specular_size) {
        return Err(DecodeError::Invalid(format!("the chosen maps {:?} are not the stored {}/{}", chosen.sizes, params.diffuse_size, params.specular_size)));
    }
    let mut maps = Vec::with_capacity(2);
    for (what, want) in [("diffuse", params.diffuse_size), ("specular", params.specular_size)] {
        let size = r.face(what)?;
        if size != want {
            return Err(DecodeError::Invalid(format!("the {what} map is {size} texels a side, its parameters say {want}")));
        }
        let n = 6 * (size + 2) * (size + 2);
        let raw = r.take(n * 12)?;
        let texels: Vec<Vec3> = raw
            .chunks_exact(12)
            .map(|c| {
                let f = |i: usize| f32::from_le_bytes(c[4 * i..4 * i + 4].try_into().expect("4 bytes"));
                Vec3::new(f(0), f(1), f(2))
            })
            .collect();
        if let Some(i) = texels.iter().position(|t| !t.is_finite() || t.min_element() < 0.0) {
            return Err(DecodeError::Invalid(format!("{what} texel {i} is {} (not finite and non-negative)", texels[i])));
        }
        maps.push(CubeMap { size, texels });
    }
    if !r.bytes.is_empty() {
        return Err(DecodeError::Invalid(format!("{} bytes after the maps", r.bytes.len())));
    }
    let specular_map = maps.pop().expect("two maps");
    let diffuse = maps.pop().expect("two maps");
    Ok((EnvironmentPlan { probe_seconds, specular_share, specular, chosen, prefilter_seconds, evaluated }, Prefiltered { diffuse, specular: specular_map, params }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::environment::LatLong;
    use crate::environment::prefilter::prefilter;

    fn sample() -> (EnvironmentPlan, Prefiltered) {
        let env = LatLong::from_fn(32, 16, |d| Vec3::new(1.0 + d.x, 0.5 + d.z.max(0.0), 0.25 + d.y * d.y));
        let maps = prefilter(&env, Params { diffuse_size: 4, specular_size: 6, exponent: 20.0 });
        let trial = |normals, error| Trial { normals, sizes: (4, 6), error };
        let plan = EnvironmentPlan { probe_seconds: 0.2, specular_share: 0.125, specular: true, chosen: trial(8, 0.19), prefilter_seconds: 0.01, evaluated: vec![trial(4, 0.3), trial(8, 0.19)] };
        (plan, maps)
    }

    #[test]
    fn a_file_reads_back_bit_for_bit_and_only_under_its_key() {
        let (plan, maps) = sample();
        let key = [7u8; 32];
        let bytes = encode(&key, &plan, &maps);
        assert_eq!(decode(&bytes, &key), Ok((plan.clone(), maps.clone())));
        assert_eq!(decode(&bytes, &[8u8; 32]), Err(DecodeError::OtherKey));
        assert_eq!(decode(b"P3\n1 1\n", &key), Err(DecodeError::Magic));
        // Every truncation and every flipped byte is refused, never read as a plan.
        for cut in [0, 7, 8, 40, 72, bytes.len() / 2, bytes.len() - 1] {
            assert!(decode(&bytes[..cut], &key).is_err(), "cut at {cut}");
        }
        for i in (0..bytes.len()).step_by(97) {
            let mut flipped = bytes.clone();
            flipped[i] ^= 0x10;
            assert!(decode(&flipped, &key).is_err(), "byte {i} flipped");
        }
        // A well-formed file that lies about its maps is refused by name (checksum recomputed).
        let mut lying = bytes[..bytes.len() - 32].to_vec();
        let at = lying.len() - 6 * 8 * 8 * 12 - 8;
        lying[at..at + 8].copy_from_slice(&5u64.to_le_bytes());
        let sum = blake3::hash(&lying);
        lying.extend_from_slice(sum.as_bytes());
        assert_eq!(decode(&lying, &key), Err(DecodeError::Invalid("the specular map is 5 texels a side, its parameters say 6".into())));
        // Well-formed files whose numbers make no plan: refused by name, never used.
        let refused = |plan: &EnvironmentPlan, maps: &Prefiltered| match decode(&encode(&key, plan, maps), &key) {
            Err(DecodeError::Invalid(why)) => why,
            other => panic!("accepted: {other:?}"),
        };
        let huge_k = EnvironmentPlan { chosen: Trial { normals: u32::MAX, ..plan.chosen }, ..plan.clone() };
        assert!(refused(&huge_k, &maps).contains("K = 4294967295"));
        let other_maps = EnvironmentPlan { chosen: Trial { sizes: (8, 16), ..plan.chosen }, ..plan.clone() };
        assert!(refused(&other_maps, &maps).contains("not the stored 4/6"));
        let nan = EnvironmentPlan { specular_share: f64::NAN, ..plan.clone() };
        assert!(refused(&nan, &maps).contains("the specular share is NaN"));
    }

    #[test]
    fn memory_keeps_the_most_recently_used() {
        let (plan, maps) = sample();
        let cache = Memory::new(2);
        let (a, b, c) = ([1u8; 32], [2u8; 32], [3u8; 32]);
        cache.put(&a, &plan, &maps);
        cache.put(&b, &plan, &maps);
        assert!(cache.get(&a).is_some()); // a is now the most recent
        cache.put(&c, &plan, &maps); // evicts b
        assert_eq!(cache.len(), 2);
        assert!(cache.get(&b).is_none());
        assert_eq!(cache.get(&a), Some((plan.clone(), maps.clone())));
        assert!(cache.get(&c).is_some());
        cache.put(&c, &plan, &maps);
        assert_eq!(cache.len(), 2, "a key put again replaces its entry");
        let none = Memory::new(0);
        none.put(&a, &plan, &maps);
        assert!(none.is_empty());
    }
}

//! The schema fingerprint: a hash of the wire layout and the schema version that every
//! process sends when it connects, so two builds with different layouts never exchange
//! garbage.

use core::mem::{align_of, offset_of, size_of};

use crate::layout::{
    BLOCKS, FIELDS, FORECAST_OUTDOOR_LEADS_MIN, FORECAST_SUN_LEADS_MIN, OBS_DIM, STEP_DIM, WINDOW,
};
use crate::wire::{MaskRequest, MaskResponse, PolicyHeader, Transition, TransitionBatchHeader};
use crate::SchemaError;

/// Bump on any change of meaning that the layout hash cannot see (units, orderings).
/// 2: transitions carry a teacher's label (`Transition::label`, `labelled`).
/// 3: the window ends with the state observer's mass-temperature estimate and the weather
/// forecast (`layout::MASS_ESTIMATE`, `layout::FORECAST`).
pub const SCHEMA_VERSION: u32 = 3;

const fn fnv1a(mut hash: u64, bytes: &[u8]) -> u64 {
    let mut i = 0;
    while i < bytes.len() {
        hash ^= bytes[i] as u64;
        hash = hash.wrapping_mul(0x0000_0100_0000_01B3);
        i += 1;
    }
    hash
}

const fn mix(hash: u64, v: usize) -> u64 {
    fnv1a(hash, &(v as u64).to_le_bytes())
}

/// `hash` with a named span of the layout (a field or a block) mixed in.
const fn mix_span(hash: u64, name: &str, offset: usize, len: usize) -> u64 {
    mix(mix(fnv1a(hash, name.as_bytes()), offset), len)
}

/// `hash` with each of `values` mixed in, in order.
const fn mix_all(mut hash: u64, values: &[u32]) -> u64 {
    let mut i = 0;
    while i < values.len() {
        hash = mix(hash, values[i] as usize);
        i += 1;
    }
    hash
}

/// `hash` with a wire struct mixed in: its name, its size, its alignment where `align_of`
/// asks for it, then the byte offset of each named field, in order.
macro_rules! mix_struct {
    ($hash:expr, $t:ident $(, $align_of:ident)?; $($field:ident),+ $(,)?) => {{
        let mut h = mix(fnv1a($hash, stringify!($t).as_bytes()), size_of::<$t>());
        $(h = mix(h, $align_of::<$t>());)?
        $(h = mix(h, offset_of!($t, $field));)+
        h
    }};
}

const fn compute() -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    h = fnv1a(h, b"hvacrl-schema");
    h = mix(h, SCHEMA_VERSION as usize);
    // State layout.
    h = mix(h, STEP_DIM);
    h = mix(h, WINDOW);
    let mut i = 0;
    while i < FIELDS.len() {
        h = mix_span(h, FIELDS[i].name, FIELDS[i].offset, FIELDS[i].len);
        i += 1;
    }
    let mut i = 0;
    while i < BLOCKS.len() {
        h = mix_span(h, BLOCKS[i].name, BLOCKS[i].offset, BLOCKS[i].len);
        i += 1;
    }
    h = mix(h, OBS_DIM);
    h = mix_all(h, &FORECAST_OUTDOOR_LEADS_MIN);
    h = mix_all(h, &FORECAST_SUN_LEADS_MIN);
    // The wire structs.
    h = mix_struct!(h, Transition, align_of;
        obs, next_obs, reward, mask, next_mask, env_id, step, action, done, truncated,
        horizon, label, labelled, zone_rewards, episode_id, policy_version);
    h = mix_struct!(h, MaskRequest;
        schema_fingerprint, request_id, client_id, env_id, day_of_year, minute_of_day, obs);
    h = mix_struct!(h, MaskResponse;
        request_id, model_version, mask, service_latency_us, source, status,
        service_fingerprint);
    h = mix_struct!(h, PolicyHeader;
        schema_fingerprint, version, byte_len, checksum, transitions_consumed, updates,
        run_tag, tensor_count, flags);
    mix_struct!(h, TransitionBatchHeader;
        seq, env_steps, mask_requests, policy_version, worker_id, generation, count,
        simulate_us, act_us, teach_us, mask_us, publish_us, wait_us, total_us)
}

const FINGERPRINT: u64 = compute();

/// This build's schema fingerprint.
pub const fn schema_fingerprint() -> u64 {
    FINGERPRINT
}

/// Check a peer's fingerprint against ours.
pub fn check_fingerprint(theirs: u64) -> Result<(), SchemaError> {
    if theirs == FINGERPRINT {
        Ok(())
    } else {
        Err(SchemaError::FingerprintMismatch {
            ours: FINGERPRINT,
            theirs,
        })
    }
}

/// FNV-1a 64 checksum of a byte payload (policy snapshots, replay blocks).
pub fn checksum64(bytes: &[u8]) -> u64 {
    fnv1a(0xCBF2_9CE4_8422_2325, bytes)
}

/// A fast checksum of a large payload (policy snapshots, megabytes): FNV-1a 64 over
/// little-endian 8-byte words, then over the remaining bytes.
pub fn checksum_words(bytes: &[u8]) -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        let mut b = [0u8; 8];
        b.copy_from_slice(w);
        h ^= u64::from_le_bytes(b);
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
    fnv1a(h, words.remainder())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mismatch_names_both_fingerprints() {
        assert!(check_fingerprint(schema_fingerprint()).is_ok());
        let err = check_fingerprint(0xDEAD_BEEF).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains(&format!("{:#018x}", schema_fingerprint())),
            "{text}"
        );
        assert!(text.contains("0x00000000deadbeef"), "{text}");
    }

    #[test]
    fn fingerprint_is_stable_within_a_build() {
        assert_eq!(schema_fingerprint(), compute());
        assert_ne!(schema_fingerprint(), 0);
        assert_ne!(checksum64(b"a"), checksum64(b"b"));
        assert_ne!(checksum_words(&[0; 17]), checksum_words(&[0; 16]));
        assert_ne!(checksum_words(&[1; 16]), checksum_words(&[2; 16]));
    }
}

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

const fn compute() -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    h = fnv1a(h, b"hvacrl-schema");
    h = mix(h, SCHEMA_VERSION as usize);
    // State layout.
    h = mix(h, STEP_DIM);
    h = mix(h, WINDOW);
    let mut i = 0;
    while i < FIELDS.len() {
        h = fnv1a(h, FIELDS[i].name.as_bytes());
        h = mix(h, FIELDS[i].offset);
        h = mix(h, FIELDS[i].len);
        i += 1;
    }
    let mut i = 0;
    while i < BLOCKS.len() {
        h = fnv1a(h, BLOCKS[i].name.as_bytes());
        h = mix(h, BLOCKS[i].offset);
        h = mix(h, BLOCKS[i].len);
        i += 1;
    }
    h = mix(h, OBS_DIM);
    let mut i = 0;
    while i < FORECAST_OUTDOOR_LEADS_MIN.len() {
        h = mix(h, FORECAST_OUTDOOR_LEADS_MIN[i] as usize);
        i += 1;
    }
    let mut i = 0;
    while i < FORECAST_SUN_LEADS_MIN.len() {
        h = mix(h, FORECAST_SUN_LEADS_MIN[i] as usize);
        i += 1;
    }
    // Transition.
    h = fnv1a(h, b"Transition");
    h = mix(h, size_of::<Transition>());
    h = mix(h, align_of::<Transition>());
    h = mix(h, offset_of!(Transition, obs));
    h = mix(h, offset_of!(Transition, next_obs));
    h = mix(h, offset_of!(Transition, reward));
    h = mix(h, offset_of!(Transition, mask));
    h = mix(h, offset_of!(Transition, next_mask));
    h = mix(h, offset_of!(Transition, env_id));
    h = mix(h, offset_of!(Transition, step));
    h = mix(h, offset_of!(Transition, action));
    h = mix(h, offset_of!(Transition, done));
    h = mix(h, offset_of!(Transition, truncated));
    h = mix(h, offset_of!(Transition, horizon));
    h = mix(h, offset_of!(Transition, label));
    h = mix(h, offset_of!(Transition, labelled));
    h = mix(h, offset_of!(Transition, zone_rewards));
    h = mix(h, offset_of!(Transition, episode_id));
    h = mix(h, offset_of!(Transition, policy_version));
    // MaskRequest.
    h = fnv1a(h, b"MaskRequest");
    h = mix(h, size_of::<MaskRequest>());
    h = mix(h, offset_of!(MaskRequest, schema_fingerprint));
    h = mix(h, offset_of!(MaskRequest, request_id));
    h = mix(h, offset_of!(MaskRequest, client_id));
    h = mix(h, offset_of!(MaskRequest, env_id));
    h = mix(h, offset_of!(MaskRequest, day_of_year));
    h = mix(h, offset_of!(MaskRequest, minute_of_day));
    h = mix(h, offset_of!(MaskRequest, obs));
    // MaskResponse.
    h = fnv1a(h, b"MaskResponse");
    h = mix(h, size_of::<MaskResponse>());
    h = mix(h, offset_of!(MaskResponse, request_id));
    h = mix(h, offset_of!(MaskResponse, model_version));
    h = mix(h, offset_of!(MaskResponse, mask));
    h = mix(h, offset_of!(MaskResponse, service_latency_us));
    h = mix(h, offset_of!(MaskResponse, source));
    h = mix(h, offset_of!(MaskResponse, status));
    h = mix(h, offset_of!(MaskResponse, service_fingerprint));
    // PolicyHeader.
    h = fnv1a(h, b"PolicyHeader");
    h = mix(h, size_of::<PolicyHeader>());
    h = mix(h, offset_of!(PolicyHeader, schema_fingerprint));
    h = mix(h, offset_of!(PolicyHeader, version));
    h = mix(h, offset_of!(PolicyHeader, byte_len));
    h = mix(h, offset_of!(PolicyHeader, checksum));
    h = mix(h, offset_of!(PolicyHeader, transitions_consumed));
    h = mix(h, offset_of!(PolicyHeader, updates));
    h = mix(h, offset_of!(PolicyHeader, run_tag));
    h = mix(h, offset_of!(PolicyHeader, tensor_count));
    h = mix(h, offset_of!(PolicyHeader, flags));
    // TransitionBatchHeader.
    h = fnv1a(h, b"TransitionBatchHeader");
    h = mix(h, size_of::<TransitionBatchHeader>());
    h = mix(h, offset_of!(TransitionBatchHeader, seq));
    h = mix(h, offset_of!(TransitionBatchHeader, env_steps));
    h = mix(h, offset_of!(TransitionBatchHeader, mask_requests));
    h = mix(h, offset_of!(TransitionBatchHeader, policy_version));
    h = mix(h, offset_of!(TransitionBatchHeader, worker_id));
    h = mix(h, offset_of!(TransitionBatchHeader, generation));
    h = mix(h, offset_of!(TransitionBatchHeader, count));
    h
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

//! The only `unsafe` of the replay file besides mapping it: viewing `Transition`s as bytes
//! and mapped bytes as `Transition`s.
//!
//! Both views rest on two properties of [`Transition`] (`shm-schema/src/wire.rs`):
//!
//! - **No padding.** It is `#[repr(C)]` and its size equals the sum of its fields' sizes
//!   (asserted below at compile time), so every one of its bytes is initialised and
//!   reading it as `[u8]` reads no uninitialised memory.
//! - **Every bit pattern is valid.** Its fields are `[f32; N]`, `f32`, `u32`, `u16`,
//!   `u8` and `u64` only: no `bool`, no enum, no reference, no `NonZero`, and its flags
//!   and tags are plain `u8`/`u16`/`u32` validated on use. Any 1,120 bytes therefore form
//!   a valid value (NaN floats included), so reading a slot never creates an invalid value
//!   even if the file were corrupt; checksums, not the type system, decide whether the
//!   bytes are the ones that were written.

use std::mem::{align_of, size_of};

use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::Transition;

// No padding: the size is exactly the sum of the field sizes (2 windows, reward, 4 u32s,
// u16 action, 2 u8 flags, the u32 horizon and u32 padding, 7 f32 zone rewards and u32 padding, 2 u64s). If a field is added, this fails until it is re-checked
// that the new field keeps every bit pattern valid.
const _: () = {
    assert!(
        size_of::<Transition>()
            == 2 * size_of::<ObsWindow>()
                + size_of::<f32>()
                + 4 * size_of::<u32>()
                + size_of::<u16>()
                + 2 * size_of::<u32>()
                + hvacrl_schema::N_ZONES * size_of::<f32>()
                + size_of::<u32>()
                + 2 * size_of::<u8>()
                + 2 * size_of::<u64>()
    );
    assert!(align_of::<Transition>() == 8);
};

/// The bytes of a slice of transitions.
///
/// # Safety
///
/// Safe to call: the `unsafe` inside is sound because `Transition` has no padding (every
/// byte initialised, asserted at compile time above), `u8` has alignment 1, the length is
/// exactly the slice's size in bytes, and the result borrows `ts`.
pub fn as_bytes(ts: &[Transition]) -> &[u8] {
    // SAFETY: `ts` is a valid, initialised slice; `Transition` has no padding bytes (const
    // assertion above), so all `size_of_val(ts)` bytes from its start are initialised;
    // `u8` needs no alignment; the returned slice borrows `ts` immutably for its lifetime.
    unsafe { std::slice::from_raw_parts(ts.as_ptr().cast::<u8>(), size_of_val(ts)) }
}

/// View bytes (a range of the mapped slot array) as transitions.
///
/// Panics if `bytes` is not 8-byte aligned or not a whole number of transitions.
///
/// # Safety
///
/// Safe to call: alignment and length are checked, every bit pattern is a valid
/// `Transition` (module docs), and the result borrows `bytes`. The mapping itself is
/// protected against concurrent writers by the file lock (see `ReplayFile`).
pub fn as_transitions(bytes: &[u8]) -> &[Transition] {
    assert_eq!(
        bytes.as_ptr() as usize % align_of::<Transition>(),
        0,
        "slot array must be 8-byte aligned"
    );
    assert_eq!(
        bytes.len() % size_of::<Transition>(),
        0,
        "slot range must hold whole transitions"
    );
    // SAFETY: the pointer is aligned for `Transition` (asserted); the length is a whole
    // number of transitions within `bytes` (asserted), so the slice stays in bounds; any
    // bytes form a valid `Transition` (only f32/u32/u16/u8/u64 fields, no padding: module
    // docs and the const assertion); the result borrows `bytes` immutably, so no `&mut`
    // to the same memory can exist meanwhile.
    unsafe {
        std::slice::from_raw_parts(
            bytes.as_ptr().cast::<Transition>(),
            bytes.len() / size_of::<Transition>(),
        )
    }
}

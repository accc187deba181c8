//! Small numeric kernels shared by the learners and the language model's inference
//! engine.

/// `e^x` for `x ≤ 0` by Cody–Waite range reduction and a degree-6 polynomial: plain,
/// vectorisable arithmetic, relative error < 2e-7, 0 below −87 (and for −∞). libm's `expf`
/// runs ~60× slower here after faer's AVX-512 kernels (transition penalties), which made
/// softmaxes dominate.
#[inline(always)]
pub fn exp_nonpos(x: f32) -> f32 {
    // Adding 1.5 · 2^23 rounds to an integer held in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let xc = x.max(-87.0);
    let t = xc * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let k = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    // r = x − n ln 2 in two parts (Cody–Waite).
    let r = xc - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let y = (((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2)
        * r
        + 1.666_666_5e-1)
        * r
        + 0.5)
        * (r * r)
        + r
        + 1.0;
    let e = y * f32::from_bits(((k + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        e
    }
}

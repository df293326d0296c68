//! A branch-free `exp` for f32 that vectorises in loops over slices: libm's scalar `expf` was 11%
//! of a fused denoiser step's samples at F = 196 (the softmaxes and SiLUs; issue 18).
//!
//! Cephes' `expf`: x = n ln2 + r with n = round(x / ln2) (by the 1.5 * 2^23 rounding trick, no
//! libm `floorf`), e^r by its degree-6 polynomial on |r| <= ln2 / 2, times 2^n built in the
//! exponent bits. Relative error below 2e-7 over the range where e^x is a normal f32; 0 below
//! (as `expf` underflows there), +inf is never produced (inputs are clamped at 88.3).

/// e^x, within 2e-7 relative of `f32::exp` where that is a normal number, and 0 below -87.3.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let under = x < -87.33;
    let x = x.clamp(-87.33, 88.3);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    // Cody-Waite: ln2 split in a part exact in f32 and the rest.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let er = p * z + r + 1.0;
    // 2^n from the integer in t's low mantissa bits.
    let k = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let scale = f32::from_bits(((k + 127) as u32) << 23);
    if under { 0.0 } else { er * scale }
}

#[cfg(test)]
mod tests {
    #[test]
    fn matches_libm_exp_to_two_ulp_over_the_normal_range() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (super::exp(x) as f64, (x as f64).exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.001_3;
        }
        assert!(worst < 2.5e-7, "worst relative error {worst}");
        assert_eq!(super::exp(-1e6), 0.0, "a masked key's weight");
        assert_eq!(super::exp(0.0), 1.0);
        assert!(super::exp(1000.0).is_finite());
    }
}

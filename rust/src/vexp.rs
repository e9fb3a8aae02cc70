//! The exponential of non-positive arguments over a slice, in a form the compiler vectorises
//! (Gaussian kernel values exp(-d^2 / 2) by the million in the residual route, where the
//! scalar libm call is a quarter of the time).
//!
//! exp(x) = 2^k p(r) with k = round(x / ln 2), r = x - k ln 2 (Cody and Waite's two-part ln 2,
//! exact for |k| < 2^11), |r| <= ln 2 / 2, and p the degree-13 Taylor polynomial (truncation
//! below 1e-17 relative); 2^k is assembled in the exponent bits. Within 4e-16 relative of libm's
//! exp on [-708, 0] (tested), exactly 1 at 0, and 0 below -708 (where exp is below 3e-308,
//! a subnormal or zero). Only IEEE additions and multiplications, never a fused multiply-add,
//! so every instruction set gives the same bits; the AVX2 copy only runs four lanes at once.

/// Arguments below this give 0 (exp(-708) = 3.3e-308 is the last normal result).
const LOWEST: f64 = -708.0;
const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// ln 2 in two parts (0.693147180369..., 1.9082149292705877e-10): the high part ends in 11 zero
/// bits, so k * LN2_HIGH is exact.
const LN2_HIGH: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
const LN2_LOW: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76);
/// 1.5 * 2^52: adding it rounds to the nearest integer, held in the low mantissa bits.
const ROUNDER: f64 = 6_755_399_441_055_744.0;
/// 1 / j! for j = 13 down to 2 (Horner order).
const INVERSE_FACTORIALS: [f64; 12] = [
    1.0 / 6_227_020_800.0,
    1.0 / 479_001_600.0,
    1.0 / 39_916_800.0,
    1.0 / 3_628_800.0,
    1.0 / 362_880.0,
    1.0 / 40_320.0,
    1.0 / 5_040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
];

#[inline(always)]
fn exp_nonpositive(x: f64) -> f64 {
    let clamped = if x < LOWEST { LOWEST } else { x };
    let shifted = clamped * LOG2_E + ROUNDER;
    let k = shifted - ROUNDER;
    let r = (clamped - k * LN2_HIGH) - k * LN2_LOW;
    let mut p = INVERSE_FACTORIALS[0];
    for &c in &INVERSE_FACTORIALS[1..] {
        p = p * r + c;
    }
    p = (p * r + 1.0) * r + 1.0;
    // k + 1023 in the exponent field: 2^k for k >= -1021 (clamped >= -708).
    let bits = shifted
        .to_bits()
        .wrapping_sub(ROUNDER.to_bits())
        .wrapping_add(1023)
        << 52;
    let value = p * f64::from_bits(bits);
    if x < LOWEST {
        0.0
    } else {
        value
    }
}

fn exp_slice_portable(values: &mut [f64], scale: f64) {
    for v in values.iter_mut() {
        *v = scale * exp_nonpositive(*v);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn exp_slice_avx2(values: &mut [f64], scale: f64) {
    for v in values.iter_mut() {
        *v = scale * exp_nonpositive(*v);
    }
}

/// Replaces each value x (x <= 0, finite) by `scale` exp(x).
pub fn scaled_exp_in_place(values: &mut [f64], scale: f64) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        unsafe { exp_slice_avx2(values, scale) };
        return;
    }
    exp_slice_portable(values, scale);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agrees_with_libm_on_the_whole_range() {
        let n = 2_000_000;
        let mut xs: Vec<f64> = (0..=n).map(|i| LOWEST * i as f64 / n as f64).collect();
        xs.extend([
            -1e-300,
            -5e-324,
            -0.5 * f64::EPSILON,
            -0.346_573_590_279_972_65,
        ]);
        let mut got = xs.clone();
        scaled_exp_in_place(&mut got, 1.0);
        let worst = xs
            .iter()
            .zip(&got)
            .map(|(x, g)| ((g - x.exp()) / x.exp()).abs())
            .fold(0.0, f64::max);
        assert!(worst < 4e-16, "largest relative error {worst:e}");
    }

    #[test]
    fn one_at_zero_zero_far_below_and_scaled() {
        let mut v = vec![0.0, -0.0, -708.5, -1e6, f64::MIN, -1.0];
        scaled_exp_in_place(&mut v, 2.5);
        assert_eq!(&v[..5], &[2.5, 2.5, 0.0, 0.0, 0.0]);
        assert!((v[5] - 2.5 * (-1.0f64).exp()).abs() <= 4e-16 * v[5]);
    }

    #[test]
    fn the_avx2_copy_gives_the_portable_bits() {
        let xs: Vec<f64> = (0..100_003).map(|i| -(i as f64) * 0.007_123).collect();
        let mut portable = xs.clone();
        exp_slice_portable(&mut portable, 1.7);
        let mut dispatched = xs;
        scaled_exp_in_place(&mut dispatched, 1.7);
        assert!(portable
            .iter()
            .zip(&dispatched)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}

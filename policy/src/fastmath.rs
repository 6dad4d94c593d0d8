//! A vectorisable, platform-independent tanh.
//!
//! The forward pass evaluates tens of thousands of tanh per step; libm's tanh
//! is a scalar call that the compiler cannot vectorise, and its last bit may
//! differ across platforms. This is a [13/6] odd rational minimax fit on the
//! clamped range (the classic form used by several BLAS-like libraries), with
//! a maximum absolute error of about 1e-7 against `f64::tanh`.

const CLAMP: f32 = 7.905_311;
const A1: f32 = 4.893_524_6e-3;
const A3: f32 = 6.372_619_3e-4;
const A5: f32 = 1.485_722_4e-5;
const A7: f32 = 5.122_297e-8;
const A9: f32 = -8.604_672e-11;
const A11: f32 = 2.000_188e-13;
const A13: f32 = -2.760_768_5e-16;
const B0: f32 = 4.893_525e-3;
const B2: f32 = 2.268_434_6e-3;
const B4: f32 = 1.185_347_1e-4;
const B6: f32 = 1.198_258_4e-6;

/// tanh of one value.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = x2 * A13 + A11;
    let p = x2 * p + A9;
    let p = x2 * p + A7;
    let p = x2 * p + A5;
    let p = x2 * p + A3;
    let p = x2 * p + A1;
    let p = x * p;
    let q = x2 * B6 + B4;
    let q = x2 * q + B2;
    let q = x2 * q + B0;
    p / q
}

/// `out[k] = tanh(a[k] + b[k])`.
#[inline]
pub fn tanh_sum(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, x), y) in out.iter_mut().zip(a).zip(b) {
        *o = tanh(x + y);
    }
}

/// `acc[k] += tanh(a[k] + b[k])`.
#[inline]
pub fn add_tanh_sum(a: &[f32], b: &[f32], acc: &mut [f32]) {
    for ((o, x), y) in acc.iter_mut().zip(a).zip(b) {
        *o += tanh(x + y);
    }
}

/// In-place tanh of a slice.
#[inline]
pub fn tanh_slice(x: &mut [f32]) {
    for v in x {
        *v = tanh(*v);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn close_to_libm() {
        let mut worst = 0.0f64;
        let mut x = -12.0f32;
        while x < 12.0 {
            let e = (super::tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(e);
            x += 0.001;
        }
        assert!(worst < 5e-7, "max abs error {worst}");
        assert_eq!(super::tanh(0.0), 0.0);
        assert!(super::tanh(100.0) <= 1.0 && super::tanh(-100.0) >= -1.0);
    }
}

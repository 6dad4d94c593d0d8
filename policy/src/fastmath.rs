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

/// `acc[k] += tanh(a[k] + b[k])`, eight lanes at a time; a short tail is
/// padded to eight lanes rather than done one value at a time.
#[inline(always)]
pub fn add_tanh_sum(a: &[f32], b: &[f32], acc: &mut [f32]) {
    let n = acc.len().min(a.len()).min(b.len());
    let (a, b, acc) = (&a[..n], &b[..n], &mut acc[..n]);
    let mut ac = acc.chunks_exact_mut(8);
    let (mut xa, mut xb) = (a.chunks_exact(8), b.chunks_exact(8));
    for ((o, x), y) in (&mut ac).zip(&mut xa).zip(&mut xb) {
        for k in 0..8 {
            o[k] += tanh(x[k] + y[k]);
        }
    }
    let (o, x, y) = (ac.into_remainder(), xa.remainder(), xb.remainder());
    if !o.is_empty() {
        let mut lanes = [0.0f32; 8];
        for ((l, x), y) in lanes.iter_mut().zip(x).zip(y) {
            *l = x + y;
        }
        for l in lanes.iter_mut() {
            *l = tanh(*l);
        }
        for (o, l) in o.iter_mut().zip(&lanes) {
            *o += l;
        }
    }
}

crate::simd::multiversion! {
    /// In-place tanh of a slice.
    pub fn tanh_slice(x: &mut [f32]) {
        for v in x {
            *v = tanh(*v);
        }
    }
}

crate::simd::multiversion! {
    /// Message sums of one graph level: for every node `i`,
    /// `acc_i = Σ_{j ∈ N(i)} tanh(a_i + b_j)` over rows of `width` values, with
    /// `N(i) = neighbours[start[i]..start[i + 1]]`.
    pub fn neighbour_tanh_sums(
        a: &[f32],
        b: &[f32],
        width: usize,
        start: &[usize],
        neighbours: &[usize],
        acc: &mut [f32],
    ) {
        let n = start.len() - 1;
        for i in 0..n {
            let dst = &mut acc[i * width..(i + 1) * width];
            dst.fill(0.0);
            let ai = &a[i * width..(i + 1) * width];
            for &j in &neighbours[start[i]..start[i + 1]] {
                add_tanh_sum(ai, &b[j * width..(j + 1) * width], dst);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    /// The dispatched (widest-SIMD) kernels equal scalar loops bit for bit.
    #[test]
    fn wide_kernels_match_scalar_bit_for_bit() {
        for width in [1, 3, 8, 13, 30, 33] {
            let n = 5;
            let start = [0, 2, 2, 5, 6, 8];
            let neighbours = [1, 3, 0, 2, 4, 0, 1, 2];
            let a: Vec<f32> = (0..n * width)
                .map(|i| (i as f32 * 0.37).sin() * 3.0)
                .collect();
            let b: Vec<f32> = (0..n * width)
                .map(|i| (i as f32 * 0.11).cos() * 4.0)
                .collect();
            let mut got = vec![1.0; n * width];
            super::neighbour_tanh_sums(&a, &b, width, &start, &neighbours, &mut got);
            let mut want = vec![0.0f32; n * width];
            for i in 0..n {
                for &j in &neighbours[start[i]..start[i + 1]] {
                    for k in 0..width {
                        want[i * width + k] += super::tanh(a[i * width + k] + b[j * width + k]);
                    }
                }
            }
            assert_eq!(got, want, "width {width}");
            let mut t = a.clone();
            super::tanh_slice(&mut t);
            let scalar: Vec<f32> = a.iter().map(|&v| super::tanh(v)).collect();
            assert_eq!(t, scalar, "width {width}");
        }
    }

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

//! Small dense layers over a flat parameter vector, allocation-free.

/// Dot product with eight independent accumulators (lets the compiler vectorise).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    (acc[0] + acc[4]) + (acc[1] + acc[5]) + (acc[2] + acc[6]) + (acc[3] + acc[7]) + tail
}

/// `y += Wᵀ x` for an input-major weight `w` (`x.len()` rows of `y.len()` values).
#[inline]
pub fn gemv_acc(w: &[f32], x: &[f32], y: &mut [f32]) {
    gemm_acc(w, x, y, 1);
}

crate::simd::multiversion! {
    /// `Y += X W` for `rows` rows at once: `x` holds `rows` input rows of
    /// `w.len() / y-width` values, `y` the `rows` output rows, both contiguous.
    ///
    /// The outputs are covered by blocks of 16, 8, 4 or fewer accumulators that
    /// stay in registers for the whole pass over the inputs (a plain row-by-row
    /// `axpy` loads and stores all of `y` once per input), and two rows share each
    /// pass, so every weight loaded serves both. Blocks may overlap at the end of
    /// a row: an output in two blocks is computed twice from the same initial
    /// value, in the same order, so the result is bit-identical to the sequential
    /// `y[k] += x[c] · w[c][k]` over `c` for every `k`, whatever the CPU.
    pub fn gemm_acc(w: &[f32], x: &[f32], y: &mut [f32], rows: usize) {
        if rows == 0 || y.is_empty() {
            return;
        }
        let (o, inputs) = (y.len() / rows, x.len() / rows);
        debug_assert_eq!(y.len(), rows * o);
        debug_assert_eq!(x.len(), rows * inputs);
        debug_assert_eq!(w.len(), inputs * o);
        let mut r = 0;
        while r + 2 <= rows {
            let (x0, x1) = x[r * inputs..(r + 2) * inputs].split_at(inputs);
            let (y0, y1) = y[r * o..(r + 2) * o].split_at_mut(o);
            gemv_rows([x0, x1], w, [y0, y1]);
            r += 2;
        }
        if r < rows {
            gemv_rows([&x[r * inputs..]], w, [&mut y[r * o..]]);
        }
    }
}

/// The product for `R` rows sharing every pass over the weight.
#[inline(always)]
fn gemv_rows<const R: usize>(x: [&[f32]; R], w: &[f32], mut y: [&mut [f32]; R]) {
    let o = y[0].len();
    let mut k = 0;
    // Disjoint passes while more than one pass's worth remains ...
    while o - k > 32 {
        gemv_blocks::<16, 2, R>(w, &x, &mut y, [k, k + 16]);
        k += 32;
    }
    // ... then one last pass whose two blocks may overlap each other only.
    match o - k {
        16.. => gemv_blocks::<16, 2, R>(w, &x, &mut y, [k, o - 16]),
        8.. => gemv_blocks::<8, 2, R>(w, &x, &mut y, [k, o - 8]),
        4.. => gemv_blocks::<4, 2, R>(w, &x, &mut y, [k, o - 4]),
        3 => gemv_blocks::<3, 1, R>(w, &x, &mut y, [k]),
        2 => gemv_blocks::<2, 1, R>(w, &x, &mut y, [k]),
        _ => gemv_blocks::<1, 1, R>(w, &x, &mut y, [k]),
    }
}

/// One pass over the inputs for `K` blocks of `B` outputs starting at
/// `starts`, in each of `R` rows. Every block's accumulators are loaded before
/// any is stored, so overlapping blocks start from the same values.
#[inline(always)]
fn gemv_blocks<const B: usize, const K: usize, const R: usize>(
    w: &[f32],
    x: &[&[f32]; R],
    y: &mut [&mut [f32]; R],
    starts: [usize; K],
) {
    let o = y[0].len();
    let mut acc = [[[0.0f32; B]; K]; R];
    for (ar, yr) in acc.iter_mut().zip(y.iter()) {
        for (a, &s) in ar.iter_mut().zip(&starts) {
            a.copy_from_slice(&yr[s..s + B]);
        }
    }
    for (c, wc) in w.chunks_exact(o).enumerate() {
        let mut wb = [[0.0f32; B]; K];
        for (b, &s) in wb.iter_mut().zip(&starts) {
            b.copy_from_slice(&wc[s..s + B]);
        }
        for (ar, xr) in acc.iter_mut().zip(x.iter()) {
            let xc = xr[c];
            for (a, b) in ar.iter_mut().zip(&wb) {
                for k in 0..B {
                    a[k] += xc * b[k];
                }
            }
        }
    }
    for (ar, yr) in acc.iter().zip(y.iter_mut()) {
        for (a, &s) in ar.iter().zip(&starts) {
            yr[s..s + B].copy_from_slice(a);
        }
    }
}

/// In-place tanh.
#[inline]
pub fn tanh_inplace(x: &mut [f32]) {
    crate::fastmath::tanh_slice(x);
}

/// Index of the largest value (first one on ties).
#[inline]
pub fn argmax(x: &[f32]) -> usize {
    let mut best = 0;
    for i in 1..x.len() {
        if x[i] > x[best] {
            best = i;
        }
    }
    best
}

/// In-place numerically stable softmax.
#[inline]
pub fn softmax_inplace(x: &mut [f32]) {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0;
    for v in x.iter_mut() {
        *v = (*v - m).exp();
        s += *v;
    }
    for v in x.iter_mut() {
        *v /= s;
    }
}

/// A linear layer `y = W x (+ b)` stored at offsets of a flat parameter vector.
///
/// The weight is stored input-major (`Wᵀ`, `[inputs × outputs]`): the column of
/// `W` that input `c` multiplies is contiguous, so a product is a sequence of
/// `y += x[c] · W[:, c]` over contiguous outputs (vectorises without
/// horizontal sums), and a block of inputs is a contiguous slice. The bias follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Linear {
    /// Offset of the weight matrix.
    pub weight: usize,
    /// Offset of the bias, if any.
    pub bias: Option<usize>,
    /// Number of inputs.
    pub inputs: usize,
    /// Number of outputs.
    pub outputs: usize,
}

impl Linear {
    /// Number of parameters.
    pub fn num_params(&self) -> usize {
        self.inputs * self.outputs + if self.bias.is_some() { self.outputs } else { 0 }
    }

    /// `y = W x + b`.
    #[inline]
    pub fn forward(&self, p: &[f32], x: &[f32], y: &mut [f32]) {
        debug_assert_eq!(x.len(), self.inputs);
        let y = &mut y[..self.outputs];
        match self.bias {
            Some(b) => y.copy_from_slice(&p[b..b + self.outputs]),
            None => y.fill(0.0),
        }
        self.forward_block(p, 0, x, y, true);
    }

    /// `y (+)= W[:, cols] x`: the product with a column block of the weight
    /// (a slice of the input), without bias. `accumulate` adds instead of overwriting.
    #[inline]
    pub fn forward_block(&self, p: &[f32], col: usize, x: &[f32], y: &mut [f32], accumulate: bool) {
        let o = self.outputs;
        debug_assert!(col + x.len() <= self.inputs);
        let y = &mut y[..o];
        if !accumulate {
            y.fill(0.0);
        }
        let w = &p[self.weight + col * o..self.weight + (col + x.len()) * o];
        gemv_acc(w, x, y);
    }

    /// `Y (+)= X W[:, cols]` for `rows` contiguous rows: row `r` of `x` is a
    /// slice of input `r`, row `r` of `y` its `outputs` values. No bias.
    #[inline]
    pub fn forward_block_rows(
        &self,
        p: &[f32],
        col: usize,
        x: &[f32],
        y: &mut [f32],
        rows: usize,
        accumulate: bool,
    ) {
        if rows == 0 {
            return;
        }
        let o = self.outputs;
        let width = x.len() / rows;
        debug_assert!(col + width <= self.inputs);
        let y = &mut y[..rows * o];
        if !accumulate {
            y.fill(0.0);
        }
        let w = &p[self.weight + col * o..self.weight + (col + width) * o];
        gemm_acc(w, &x[..rows * width], y, rows);
    }

    /// `Y = X Wᵀ + b` for `rows` contiguous rows of whole inputs.
    #[inline]
    pub fn forward_rows(&self, p: &[f32], x: &[f32], y: &mut [f32], rows: usize) {
        let o = self.outputs;
        let y = &mut y[..rows * o];
        match self.bias {
            Some(b) => {
                for yr in y.chunks_exact_mut(o) {
                    yr.copy_from_slice(&p[b..b + o]);
                }
            }
            None => y.fill(0.0),
        }
        self.forward_block_rows(p, 0, &x[..rows * self.inputs], y, rows, true);
    }

    /// `y += b` (no-op without bias).
    #[inline]
    pub fn add_bias(&self, p: &[f32], y: &mut [f32]) {
        if let Some(b) = self.bias {
            for (yr, br) in y[..self.outputs].iter_mut().zip(&p[b..b + self.outputs]) {
                *yr += br;
            }
        }
    }

    /// The bias values (empty without bias).
    #[inline]
    pub fn bias_slice<'a>(&self, p: &'a [f32]) -> &'a [f32] {
        match self.bias {
            Some(b) => &p[b..b + self.outputs],
            None => &[],
        }
    }
}

/// The two-layer MLP every learnable function uses: Linear, tanh, Linear (the
/// final activation is applied by the caller, which knows what it is).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Mlp {
    /// Input layer.
    pub first: Linear,
    /// Output layer.
    pub second: Linear,
}

impl Mlp {
    /// Number of parameters.
    pub fn num_params(&self) -> usize {
        self.first.num_params() + self.second.num_params()
    }
    /// Input width.
    pub fn inputs(&self) -> usize {
        self.first.inputs
    }
    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.first.outputs
    }
    /// Output width.
    pub fn outputs(&self) -> usize {
        self.second.outputs
    }

    /// `y = W2 tanh(W1 x + b1) + b2`, using `hidden` as scratch.
    #[inline]
    pub fn forward(&self, p: &[f32], x: &[f32], hidden: &mut [f32], y: &mut [f32]) {
        let h = &mut hidden[..self.first.outputs];
        self.first.forward(p, x, h);
        tanh_inplace(h);
        self.second.forward(p, h, y);
    }
}

/// Hands out consecutive offsets of a flat parameter vector.
#[derive(Debug, Default)]
pub struct LayoutBuilder {
    next: usize,
}

impl LayoutBuilder {
    /// A linear layer.
    pub fn linear(&mut self, inputs: usize, outputs: usize, bias: bool) -> Linear {
        let weight = self.next;
        self.next += inputs * outputs;
        let b = if bias {
            let b = self.next;
            self.next += outputs;
            Some(b)
        } else {
            None
        };
        Linear {
            weight,
            bias: b,
            inputs,
            outputs,
        }
    }
    /// A two-layer MLP with biases.
    pub fn mlp(&mut self, inputs: usize, hidden: usize, outputs: usize) -> Mlp {
        let first = self.linear(inputs, hidden, true);
        let second = self.linear(hidden, outputs, true);
        Mlp { first, second }
    }
    /// Parameters handed out so far.
    pub fn len(&self) -> usize {
        self.next
    }
    /// True when nothing was handed out.
    pub fn is_empty(&self) -> bool {
        self.next == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_matches_naive() {
        let a: Vec<f32> = (0..37).map(|i| i as f32 * 0.1).collect();
        let b: Vec<f32> = (0..37).map(|i| 1.0 - i as f32 * 0.05).collect();
        let naive: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dot(&a, &b) - naive).abs() < 1e-4);
    }

    /// `y += a * x`: the row-by-row product the blocked kernels replace.
    fn axpy(a: f32, x: &[f32], y: &mut [f32]) {
        for (yi, xi) in y.iter_mut().zip(x) {
            *yi += a * xi;
        }
    }

    /// The blocked product is bit-identical to row-by-row axpy for every width.
    #[test]
    fn gemv_matches_axpy_bit_for_bit() {
        for o in 1..70 {
            for inputs in [1, 3, 20, 31] {
                let w: Vec<f32> = (0..o * inputs)
                    .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
                    .collect();
                let x: Vec<f32> = (0..inputs).map(|i| (i as f32 * 0.7).cos()).collect();
                let init: Vec<f32> = (0..o).map(|i| (i as f32 * 0.3).sin()).collect();
                let mut want = init.clone();
                for (xc, wc) in x.iter().zip(w.chunks_exact(o)) {
                    axpy(*xc, wc, &mut want);
                }
                let mut got = init.clone();
                gemv_acc(&w, &x, &mut got);
                assert_eq!(got, want, "outputs {o}, inputs {inputs}");
                // Three rows at once (a pair and a single) give the same rows.
                let xs: Vec<f32> = [x.clone(), x.iter().map(|v| -v).collect(), x.clone()].concat();
                let mut ys = [init.clone(), init.clone(), init.clone()].concat();
                gemm_acc(&w, &xs, &mut ys, 3);
                let mut neg = init.clone();
                for (xc, wc) in x.iter().zip(w.chunks_exact(o)) {
                    axpy(-*xc, wc, &mut neg);
                }
                assert_eq!(
                    ys,
                    [want.clone(), neg, want.clone()].concat(),
                    "outputs {o}, 3 rows"
                );
            }
        }
    }

    #[test]
    fn block_products_add_up_to_whole() {
        let mut lb = LayoutBuilder::default();
        let l = lb.linear(5, 3, true);
        let p: Vec<f32> = (0..lb.len()).map(|i| (i as f32 * 0.37).sin()).collect();
        let x = [0.5, -1.0, 2.0, 0.25, -0.75];
        let mut whole = [0.0; 3];
        l.forward(&p, &x, &mut whole);
        let mut parts = [0.0; 3];
        l.forward_block(&p, 0, &x[..2], &mut parts, false);
        l.forward_block(&p, 2, &x[2..], &mut parts, true);
        l.add_bias(&p, &mut parts);
        for k in 0..3 {
            assert!((whole[k] - parts[k]).abs() < 1e-5);
        }
    }
}

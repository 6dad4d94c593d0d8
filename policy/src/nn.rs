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

/// `y += a * x`.
#[inline]
pub fn axpy(a: f32, x: &[f32], y: &mut [f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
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
        for (xc, wc) in x.iter().zip(w.chunks_exact(o)) {
            axpy(*xc, wc, y);
        }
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

//! A small, fast multilayer perceptron for the learners: ReLU hidden layers, a linear head,
//! hand-written backward passes, and a fused in-place Adam.
//!
//! Why not candle's autograd: one DQN update at batch 64 over a 16,384-way head took
//! ~140 ms in stock candle (DESIGN.md) because the target network's full forward, the
//! online forward through the whole head, and an optimizer that sweeps 4.2 M parameters
//! through temporary tensors dominate. Here
//! - matrices live in preallocated buffers and products go through faer's GEMM;
//! - the online Q(s, a) uses only the taken action's row of the head (a dot product), and
//!   its gradient touches only those rows ([`Mlp::backward_rows`]);
//! - the target max can be taken inside the mask by dot products with the allowed rows only
//!   ([`Mlp::head_rows`]);
//! - Adam is one pass over each parameter with the gradient scale (clipping) folded in, and
//!   rows of the head without gradient skip reading it.
//!
//! Layout: a layer's weight is row-major `[out][in]` (Hugging Face / candle-nn `Linear`
//! order, so checkpoints load in candle as `weight` tensors of shape `[out, in]`).
//! Activations are column-major `features × batch` (one sample's vector is contiguous).

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use hvacrl_schema::Rng;
use rayon::prelude::*;

/// Multiply-adds below which a GEMM runs on the calling thread: waking the pool costs more
/// than it saves (a worker's greedy step over its 4 environments is ~0.15 M per layer; it
/// took three times as long in threads as on one thread, where the pool's other thread is
/// another worker's).
const PAR_MIN_MACS: usize = 1 << 20;

/// Parallelism for a GEMM of `m × k` by `k × n`: the global rayon pool when it has more
/// than one thread and the product is large enough to share.
fn par(m: usize, k: usize, n: usize) -> Par {
    let threads = rayon::current_num_threads();
    if threads > 1 && m.saturating_mul(k).saturating_mul(n) >= PAR_MIN_MACS {
        Par::rayon(threads)
    } else {
        Par::Seq
    }
}

/// One dense layer.
#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub n_in: usize,
    pub n_out: usize,
    /// Row-major `[n_out][n_in]`.
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl Linear {
    /// PyTorch's default initialisation (Kaiming-uniform with a = √5): weights and biases
    /// uniform in ±1/√n_in.
    pub fn new(n_in: usize, n_out: usize, rng: &mut Rng) -> Linear {
        let bound = 1.0 / (n_in as f64).sqrt();
        let mut draw = || uniform(rng, -bound, bound) as f32;
        let w = (0..n_in * n_out).map(|_| draw()).collect();
        let b = (0..n_out).map(|_| draw()).collect();
        Linear { n_in, n_out, w, b }
    }

    /// The weight as a column-major `n_in × n_out` matrix (the transpose of W).
    fn wt(&self) -> MatRef<'_, f32> {
        MatRef::from_column_major_slice(&self.w, self.n_in, self.n_out)
    }

    /// Row `o` of W (the weights into output `o`).
    pub fn row(&self, o: usize) -> &[f32] {
        &self.w[o * self.n_in..(o + 1) * self.n_in]
    }

    /// `out (n_out × batch) = W x + b`.
    fn forward(&self, x: &[f32], batch: usize, out: &mut [f32]) {
        debug_assert_eq!(x.len(), self.n_in * batch);
        debug_assert_eq!(out.len(), self.n_out * batch);
        for col in out.chunks_exact_mut(self.n_out) {
            col.copy_from_slice(&self.b);
        }
        let xm = MatRef::from_column_major_slice(x, self.n_in, batch);
        let om = MatMut::from_column_major_slice_mut(out, self.n_out, batch);
        matmul(
            om,
            Accum::Add,
            self.wt().transpose(),
            xm,
            1.0,
            par(self.n_out, self.n_in, batch),
        );
    }
}

/// Gradients of an [`Mlp`]'s parameters, same shapes.
#[derive(Clone, Debug)]
pub struct Grads {
    pub w: Vec<Vec<f32>>,
    pub b: Vec<Vec<f32>>,
    /// Rows of the head whose gradient may be non-zero when only some rows were touched
    /// (`None`: the whole head is dense).
    head_rows: Option<Vec<bool>>,
}

impl Grads {
    fn zeros(mlp: &Mlp) -> Grads {
        Grads {
            w: mlp.layers.iter().map(|l| vec![0.0; l.w.len()]).collect(),
            b: mlp.layers.iter().map(|l| vec![0.0; l.b.len()]).collect(),
            head_rows: None,
        }
    }

    /// Squared L2 norm over every parameter (skipping untouched head rows).
    pub fn norm_sq(&self) -> f64 {
        let last = self.w.len() - 1;
        let mut s = 0.0f64;
        for (i, (w, b)) in self.w.iter().zip(&self.b).enumerate() {
            match (&self.head_rows, i == last) {
                (Some(rows), true) => {
                    let n_in = w.len() / rows.len();
                    for (o, &t) in rows.iter().enumerate() {
                        if t {
                            s += sq(&w[o * n_in..(o + 1) * n_in]) + (b[o] as f64).powi(2);
                        }
                    }
                }
                _ => s += sq(w) + sq(b),
            }
        }
        s
    }
}

/// Uniform in `[lo, hi)`.
pub fn uniform(rng: &mut Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

fn sq(v: &[f32]) -> f64 {
    v.iter().map(|&x| (x as f64) * (x as f64)).sum()
}

/// Reusable buffers of one forward/backward pass.
#[derive(Clone, Debug, Default)]
pub struct Workspace {
    batch: usize,
    /// `acts[0]` is the input; `acts[l + 1]` the output of layer l (post-ReLU for hidden).
    acts: Vec<Vec<f32>>,
    /// Gradient buffers, one per activation.
    dacts: Vec<Vec<f32>>,
}

impl Workspace {
    fn prepare(&mut self, mlp: &Mlp, batch: usize) {
        let sizes = mlp.sizes();
        if self.batch == batch && self.acts.len() == sizes.len() {
            return;
        }
        self.batch = batch;
        self.acts = sizes.iter().map(|&n| vec![0.0; n * batch]).collect();
        self.dacts = sizes.iter().map(|&n| vec![0.0; n * batch]).collect();
    }

    /// The batch's input buffer (`n_in × batch`, column-major) to fill before a forward.
    pub fn input_mut(&mut self, mlp: &Mlp, batch: usize) -> &mut [f32] {
        self.prepare(mlp, batch);
        &mut self.acts[0]
    }

    /// The last hidden layer's activations after [`Mlp::forward_hidden`].
    pub fn hidden(&self) -> &[f32] {
        &self.acts[self.acts.len() - 2]
    }

    /// The head's output after [`Mlp::forward`] (`n_out × batch`).
    pub fn output(&self) -> &[f32] {
        &self.acts[self.acts.len() - 1]
    }

    /// The batch size prepared.
    pub fn batch(&self) -> usize {
        self.batch
    }
}

/// A multilayer perceptron: ReLU after every layer but the last.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// Layers of the given widths, `sizes = [n_in, hidden…, n_out]`.
    pub fn new(sizes: &[usize], rng: &mut Rng) -> Mlp {
        assert!(
            sizes.len() >= 2,
            "an MLP needs at least an input and an output"
        );
        let layers = sizes
            .windows(2)
            .map(|w| Linear::new(w[0], w[1], rng))
            .collect();
        Mlp { layers }
    }

    /// `[n_in, hidden…, n_out]`.
    pub fn sizes(&self) -> Vec<usize> {
        let mut s = vec![self.layers[0].n_in];
        s.extend(self.layers.iter().map(|l| l.n_out));
        s
    }

    pub fn n_in(&self) -> usize {
        self.layers[0].n_in
    }

    pub fn n_out(&self) -> usize {
        self.head().n_out
    }

    /// The output layer.
    pub fn head(&self) -> &Linear {
        &self.layers[self.layers.len() - 1]
    }

    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.layers.iter().map(|l| l.w.len() + l.b.len()).sum()
    }

    /// Forward through the hidden layers only (the input must be in
    /// [`Workspace::input_mut`]); the result is [`Workspace::hidden`].
    pub fn forward_hidden(&self, ws: &mut Workspace) {
        let batch = ws.batch;
        let n = self.layers.len();
        for (l, layer) in self.layers[..n - 1].iter().enumerate() {
            let (before, after) = ws.acts.split_at_mut(l + 1);
            let out = &mut after[0];
            layer.forward(&before[l], batch, out);
            for v in out.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }

    /// Full forward; the result is [`Workspace::output`].
    pub fn forward(&self, ws: &mut Workspace) {
        self.forward_hidden(ws);
        let n = self.layers.len();
        let batch = ws.batch;
        let (before, after) = ws.acts.split_at_mut(n);
        self.layers[n - 1].forward(&before[n - 1], batch, &mut after[0]);
    }

    /// The head alone over a batch of hidden vectors (`n_hidden × batch` → `n_out × batch`).
    pub fn head_forward(&self, h: &[f32], batch: usize, out: &mut [f32]) {
        self.head().forward(h, batch, out);
    }

    /// The head over one hidden vector (`out.len() == n_out`).
    pub fn head_forward_one(&self, h: &[f32], out: &mut [f32]) {
        self.head().forward(h, 1, out);
    }

    /// Head outputs `rows` for one sample's hidden vector `h`: `out[k] = W[rows[k]]·h + b`.
    pub fn head_rows(&self, h: &[f32], rows: impl Iterator<Item = usize>, out: &mut Vec<f32>) {
        let head = self.head();
        out.clear();
        out.extend(rows.map(|o| dot(head.row(o), h) + head.b[o]));
    }

    /// Backward through the hidden layers from `ws.dacts[last hidden]`, accumulating into
    /// `g` (layers below the head).
    fn backward_hidden(&self, ws: &mut Workspace, g: &mut Grads) {
        let batch = ws.batch;
        let n = self.layers.len();
        for l in (0..n - 1).rev() {
            let layer = &self.layers[l];
            // ReLU: zero the gradient where the output was clamped.
            {
                let (a, d) = (&ws.acts[l + 1], &mut ws.dacts[l + 1]);
                for (dv, &av) in d.iter_mut().zip(a) {
                    if av <= 0.0 {
                        *dv = 0.0;
                    }
                }
            }
            linear_backward(
                layer,
                &ws.acts[l],
                &ws.dacts[l + 1],
                batch,
                &mut g.w[l],
                &mut g.b[l],
            );
            if l > 0 {
                let (lo, hi) = ws.dacts.split_at_mut(l + 1);
                input_grad(layer, &hi[0], batch, &mut lo[l]);
            }
        }
    }

    /// Backward of a loss whose gradient w.r.t. the head's outputs is dense (`d_out`,
    /// `n_out × batch`). Overwrites `g`.
    pub fn backward_dense(&self, ws: &mut Workspace, d_out: &[f32], g: &mut Grads) {
        let batch = ws.batch;
        let n = self.layers.len();
        zero_grads(g);
        g.head_rows = None;
        let head = &self.layers[n - 1];
        linear_backward(
            head,
            &ws.acts[n - 1],
            d_out,
            batch,
            &mut g.w[n - 1],
            &mut g.b[n - 1],
        );
        input_grad(head, d_out, batch, &mut ws.dacts[n - 1]);
        self.backward_hidden(ws, g);
    }

    /// Backward of a loss that depends on one head output per sample: `rows[i]` is the
    /// output used by sample i and `d[i]` the loss gradient w.r.t. it. Only those rows of
    /// the head get a gradient. Overwrites `g` (the head's previous rows are cleared).
    pub fn backward_rows(&self, ws: &mut Workspace, rows: &[usize], d: &[f32], g: &mut Grads) {
        let batch = ws.batch;
        let n = self.layers.len();
        let head = &self.layers[n - 1];
        let n_h = head.n_in;
        // Clear what the last sparse backward touched (or everything after a dense one).
        match g.head_rows.take() {
            Some(mut touched) => {
                for (o, t) in touched.iter_mut().enumerate() {
                    if *t {
                        g.w[n - 1][o * n_h..(o + 1) * n_h].fill(0.0);
                        g.b[n - 1][o] = 0.0;
                        *t = false;
                    }
                }
                g.head_rows = Some(touched);
            }
            None => {
                g.w[n - 1].fill(0.0);
                g.b[n - 1].fill(0.0);
                g.head_rows = Some(vec![false; head.n_out]);
            }
        }
        for gw in &mut g.w[..n - 1] {
            gw.fill(0.0);
        }
        for gb in &mut g.b[..n - 1] {
            gb.fill(0.0);
        }
        let touched = g.head_rows.as_mut().expect("set above");
        let h = &ws.acts[n - 1];
        let dh = &mut ws.dacts[n - 1];
        for i in 0..batch {
            let (o, di) = (rows[i], d[i]);
            touched[o] = true;
            let hi = &h[i * n_h..(i + 1) * n_h];
            let gw = &mut g.w[n - 1][o * n_h..(o + 1) * n_h];
            for (gv, &hv) in gw.iter_mut().zip(hi) {
                *gv += di * hv;
            }
            g.b[n - 1][o] += di;
            let wrow = head.row(o);
            for (dv, &wv) in dh[i * n_h..(i + 1) * n_h].iter_mut().zip(wrow) {
                *dv = di * wv;
            }
        }
        self.backward_hidden(ws, g);
    }

    /// A zeroed gradient of this network's shape.
    pub fn zero_grads(&self) -> Grads {
        Grads::zeros(self)
    }

    /// Copy the parameters of `other` (same shape) into this network.
    pub fn copy_from(&mut self, other: &Mlp) {
        for (a, b) in self.layers.iter_mut().zip(&other.layers) {
            a.w.copy_from_slice(&b.w);
            a.b.copy_from_slice(&b.b);
        }
    }
}

fn zero_grads(g: &mut Grads) {
    for v in g.w.iter_mut().chain(g.b.iter_mut()) {
        v.fill(0.0);
    }
}

/// `gw += d xᵀ` (as row-major `[out][in]`) and `gb += Σ_batch d`.
fn linear_backward(
    layer: &Linear,
    x: &[f32],
    d: &[f32],
    batch: usize,
    gw: &mut [f32],
    gb: &mut [f32],
) {
    // gWᵀ (n_in × n_out, column-major = row-major W) += x (n_in × B) · dᵀ (B × n_out)
    let xm = MatRef::from_column_major_slice(x, layer.n_in, batch);
    let dm = MatRef::from_column_major_slice(d, layer.n_out, batch);
    let gm = MatMut::from_column_major_slice_mut(gw, layer.n_in, layer.n_out);
    let par = par(layer.n_in, batch, layer.n_out);
    matmul(gm, Accum::Add, xm, dm.transpose(), 1.0, par);
    for col in d.chunks_exact(layer.n_out) {
        for (g, &v) in gb.iter_mut().zip(col) {
            *g += v;
        }
    }
}

/// `dx (n_in × B) = Wᵀ d`.
fn input_grad(layer: &Linear, d: &[f32], batch: usize, dx: &mut [f32]) {
    let dm = MatRef::from_column_major_slice(d, layer.n_out, batch);
    let xm = MatMut::from_column_major_slice_mut(dx, layer.n_in, batch);
    let par = par(layer.n_in, layer.n_out, batch);
    matmul(xm, Accum::Replace, layer.wt(), dm, 1.0, par);
}

/// `out (n_out × batch) = W x + b` for a row-major `W` (`n_out × n_in`) given as slices.
pub fn affine(
    w: &[f32],
    b: &[f32],
    n_in: usize,
    n_out: usize,
    x: &[f32],
    batch: usize,
    out: &mut [f32],
) {
    debug_assert_eq!(w.len(), n_in * n_out);
    for col in out.chunks_exact_mut(n_out) {
        col.copy_from_slice(b);
    }
    let wt = MatRef::from_column_major_slice(w, n_in, n_out);
    let xm = MatRef::from_column_major_slice(x, n_in, batch);
    let om = MatMut::from_column_major_slice_mut(out, n_out, batch);
    matmul(
        om,
        Accum::Add,
        wt.transpose(),
        xm,
        1.0,
        par(n_out, n_in, batch),
    );
}

/// Dot product with four accumulators (vectorises).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Adam (Kingma & Ba) with PyTorch's defaults, fused and in place.
#[derive(Clone, Debug)]
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken.
    pub t: u64,
    m: Grads,
    v: Grads,
}

impl Adam {
    pub fn new(mlp: &Mlp, lr: f64) -> Adam {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: Grads::zeros(mlp),
            v: Grads::zeros(mlp),
        }
    }

    /// The moment buffers (for checkpoints): first and second moments.
    pub fn moments(&self) -> (&Grads, &Grads) {
        (&self.m, &self.v)
    }

    /// Mutable moment buffers (to restore a checkpoint).
    pub fn moments_mut(&mut self) -> (&mut Grads, &mut Grads) {
        (&mut self.m, &mut self.v)
    }

    /// One step with the gradient scaled by `scale` (e.g. for clipping).
    pub fn step(&mut self, mlp: &mut Mlp, g: &Grads, scale: f32) {
        self.t += 1;
        let t = self.t as i32;
        let c = Coeffs {
            b1: self.beta1 as f32,
            b2: self.beta2 as f32,
            // lr·√(1−β2ᵗ)/(1−β1ᵗ) and ε·√(1−β2ᵗ): PyTorch's formulation.
            step: (self.lr * (1.0 - self.beta2.powi(t)).sqrt() / (1.0 - self.beta1.powi(t))) as f32,
            eps: (self.eps * (1.0 - self.beta2.powi(t)).sqrt()) as f32,
            scale,
        };
        let last = mlp.layers.len() - 1;
        for (l, layer) in mlp.layers.iter_mut().enumerate() {
            let n_in = layer.n_in;
            let rows = if l == last {
                g.head_rows.as_deref()
            } else {
                None
            };
            adam_rows(
                &mut layer.w,
                &mut self.m.w[l],
                &mut self.v.w[l],
                &g.w[l],
                n_in,
                rows,
                &c,
            );
            adam_rows(
                &mut layer.b,
                &mut self.m.b[l],
                &mut self.v.b[l],
                &g.b[l],
                1,
                rows,
                &c,
            );
        }
    }
}

struct Coeffs {
    b1: f32,
    b2: f32,
    step: f32,
    eps: f32,
    scale: f32,
}

/// Adam over a parameter laid out in rows of `row_len`; rows marked untouched in `rows`
/// have a zero gradient and skip reading it.
fn adam_rows(
    p: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    g: &[f32],
    row_len: usize,
    rows: Option<&[bool]>,
    c: &Coeffs,
) {
    const CHUNK_ROWS: usize = 256;
    let chunk = CHUNK_ROWS * row_len;
    type Chunk<'a> = (
        usize,
        ((&'a mut [f32], &'a mut [f32]), (&'a mut [f32], &'a [f32])),
    );
    let work = |(k, ((p, m), (v, g))): Chunk<'_>| match rows {
        None => adam_dense(p, m, v, g, c),
        Some(rows) => {
            let first = k * CHUNK_ROWS;
            for (r, (((p, m), v), g)) in p
                .chunks_mut(row_len)
                .zip(m.chunks_mut(row_len))
                .zip(v.chunks_mut(row_len))
                .zip(g.chunks(row_len))
                .enumerate()
            {
                if rows[first + r] {
                    adam_dense(p, m, v, g, c);
                } else {
                    adam_zero(p, m, v, c);
                }
            }
        }
    };
    if p.len() >= 1 << 16 && rayon::current_num_threads() > 1 {
        p.par_chunks_mut(chunk)
            .zip(m.par_chunks_mut(chunk))
            .zip(v.par_chunks_mut(chunk).zip(g.par_chunks(chunk)))
            .enumerate()
            .for_each(work);
    } else {
        p.chunks_mut(chunk)
            .zip(m.chunks_mut(chunk))
            .zip(v.chunks_mut(chunk).zip(g.chunks(chunk)))
            .enumerate()
            .for_each(work);
    }
}

/// Moments below this are flushed to zero. A head row without gradient decays its first
/// moment by β1 = 0.9 per step and reaches the subnormal range (< 1.2e-38) after ~800
/// steps; x86 computes on subnormals up to ~100× slower, which made long runs' updates
/// about twice as slow as short benchmarks. The flushed values are far below anything an
/// f32 parameter update can resolve.
const FLUSH: f32 = 1e-30;

#[inline]
fn flush(x: f32) -> f32 {
    if x.abs() < FLUSH {
        0.0
    } else {
        x
    }
}

#[inline]
fn adam_dense(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], c: &Coeffs) {
    for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
        let g = g * c.scale;
        *m = flush(c.b1 * *m + (1.0 - c.b1) * g);
        *v = flush(c.b2 * *v + (1.0 - c.b2) * g * g);
        *p -= c.step * *m / (v.sqrt() + c.eps);
    }
}

#[inline]
fn adam_zero(p: &mut [f32], m: &mut [f32], v: &mut [f32], c: &Coeffs) {
    for ((p, m), v) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()) {
        *m = flush(*m * c.b1);
        *v = flush(*v * c.b2);
        *p -= c.step * *m / (v.sqrt() + c.eps);
    }
}

/// Scale that clips a gradient to global L2 norm `max_norm` (1 when already inside).
pub fn clip_scale(g: &Grads, max_norm: f64) -> f32 {
    let norm = g.norm_sq().sqrt();
    if max_norm > 0.0 && norm > max_norm {
        (max_norm / (norm + 1e-6)) as f32
    } else {
        1.0
    }
}

#[cfg(test)]
impl Mlp {
    /// Weight `k` (or bias `k`) of layer `l`, for the finite-difference tests.
    pub(crate) fn param_mut(&mut self, l: usize, k: usize, bias: bool) -> &mut f32 {
        if bias {
            &mut self.layers[l].b[k]
        } else {
            &mut self.layers[l].w[k]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(sizes: &[usize], seed: u64) -> Mlp {
        Mlp::new(sizes, &mut Rng::seed_from_u64(seed))
    }

    fn fill_input(ws: &mut Workspace, mlp: &Mlp, batch: usize, seed: u64) {
        let mut rng = Rng::seed_from_u64(seed);
        for v in ws.input_mut(mlp, batch) {
            *v = uniform(&mut rng, -2.0, 2.0) as f32;
        }
    }

    /// Plain reference forward of one sample.
    fn reference(mlp: &Mlp, x: &[f32]) -> Vec<f32> {
        let mut a = x.to_vec();
        for (l, layer) in mlp.layers.iter().enumerate() {
            let mut o: Vec<f32> = (0..layer.n_out)
                .map(|r| dot(layer.row(r), &a) + layer.b[r])
                .collect();
            if l + 1 < mlp.layers.len() {
                o.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            a = o;
        }
        a
    }

    #[test]
    fn forward_matches_a_plain_loop() {
        let mlp = net(&[13, 17, 9, 21], 1);
        let mut ws = Workspace::default();
        fill_input(&mut ws, &mlp, 5, 2);
        let x = ws.acts[0].clone();
        mlp.forward(&mut ws);
        for i in 0..5 {
            let r = reference(&mlp, &x[i * 13..(i + 1) * 13]);
            for (a, b) in r.iter().zip(&ws.output()[i * 21..(i + 1) * 21]) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
        // head_rows agrees with the full head.
        mlp.forward_hidden(&mut ws);
        let h = ws.hidden()[9..18].to_vec();
        let mut out = Vec::new();
        mlp.head_rows(&h, [0usize, 7, 20].into_iter(), &mut out);
        let full = reference(&mlp, &x[13..26]);
        for (k, &o) in [0usize, 7, 20].iter().enumerate() {
            assert!((out[k] - full[o]).abs() < 1e-5);
        }
    }

    /// Loss = Σ_i c_i · out[rows_i, i] (+ dense variant Σ d ⊙ out); check against central
    /// differences in f64-ish precision.
    #[test]
    fn gradients_match_finite_differences() {
        let sizes = [6, 8, 7, 5];
        let batch = 4;
        let mlp = net(&sizes, 3);
        let mut ws = Workspace::default();
        fill_input(&mut ws, &mlp, batch, 4);
        let x = ws.acts[0].clone();
        let rows = [1usize, 4, 1, 0];
        let coef = [0.7f32, -1.3, 0.4, 2.0];
        let mut dense = vec![0f32; 5 * batch];
        let mut rng = Rng::seed_from_u64(9);
        dense
            .iter_mut()
            .for_each(|v| *v = uniform(&mut rng, -1.0, 1.0) as f32);

        let loss_rows = |m: &Mlp| -> f64 {
            (0..batch)
                .map(|i| coef[i] as f64 * reference(m, &x[i * 6..(i + 1) * 6])[rows[i]] as f64)
                .sum()
        };
        let loss_dense = |m: &Mlp| -> f64 {
            (0..batch)
                .map(|i| {
                    let o = reference(m, &x[i * 6..(i + 1) * 6]);
                    (0..5)
                        .map(|k| dense[i * 5 + k] as f64 * o[k] as f64)
                        .sum::<f64>()
                })
                .sum()
        };

        let mut g = mlp.zero_grads();
        for mode in 0..3 {
            mlp.forward(&mut ws);
            if mode == 1 {
                mlp.backward_dense(&mut ws, &dense, &mut g);
            } else {
                // Twice sparse (mode 2 after a dense pass) checks the clearing logic.
                mlp.backward_rows(&mut ws, &rows, &coef, &mut g);
            }
            let loss = |m: &Mlp| {
                if mode == 1 {
                    loss_dense(m)
                } else {
                    loss_rows(m)
                }
            };
            let h = 2e-3f32;
            for l in 0..mlp.layers.len() {
                let (nw, nb) = (mlp.layers[l].w.len(), mlp.layers[l].b.len());
                // Every 5th weight, every bias.
                for (bias, ks) in [(false, (0..nw).step_by(5)), (true, (0..nb).step_by(1))] {
                    for k in ks {
                        let mut p = mlp.clone();
                        *p.param_mut(l, k, bias) += h;
                        let up = loss(&p);
                        *p.param_mut(l, k, bias) -= 2.0 * h;
                        let down = loss(&p);
                        let fd = (up - down) / (2.0 * h as f64);
                        let an = if bias { g.b[l][k] } else { g.w[l][k] } as f64;
                        let what = if bias { "b" } else { "w" };
                        assert!(
                            (fd - an).abs() < 5e-3 * (1.0 + fd.abs()),
                            "mode {mode} layer {l} {what}[{k}]: fd {fd} analytic {an}"
                        );
                    }
                }
            }
        }
    }

    /// The fused sparse-row Adam equals a dense Adam fed the same (mostly zero) gradient.
    #[test]
    fn sparse_adam_equals_dense_adam() {
        let sizes = [4, 6, 300];
        let mut a = net(&sizes, 5);
        let mut b = a.clone();
        let mut oa = Adam::new(&a, 1e-2);
        let mut ob = Adam::new(&b, 1e-2);
        let mut ws = Workspace::default();
        for step in 0..5 {
            fill_input(&mut ws, &a, 3, 10 + step);
            a.forward(&mut ws);
            let rows = [step as usize, 299, 17];
            let d = [0.5f32, -1.0, 2.0];
            let mut ga = a.zero_grads();
            a.backward_rows(&mut ws, &rows, &d, &mut ga);
            let mut gd = ga.clone();
            gd.head_rows = None;
            let s = clip_scale(&ga, 0.5);
            assert_eq!(s, clip_scale(&gd, 0.5));
            oa.step(&mut a, &ga, s);
            ob.step(&mut b, &gd, s);
            b.layers.iter().zip(&a.layers).for_each(|(x, y)| {
                for (p, q) in x.w.iter().zip(&y.w) {
                    assert!((p - q).abs() < 1e-7);
                }
            });
        }
    }

    /// A tiny regression problem converges (the whole loop works).
    #[test]
    fn adam_fits_a_linear_target() {
        let mut mlp = net(&[3, 16, 2], 7);
        let mut opt = Adam::new(&mlp, 1e-2);
        let mut ws = Workspace::default();
        let mut g = mlp.zero_grads();
        let mut last = f64::MAX;
        for step in 0..400 {
            fill_input(&mut ws, &mlp, 32, 100 + step);
            let x = ws.acts[0].clone();
            mlp.forward(&mut ws);
            let mut d = vec![0f32; 2 * 32];
            let mut loss = 0.0;
            for i in 0..32 {
                let t = [x[i * 3] - 0.5 * x[i * 3 + 1], x[i * 3 + 2]];
                for k in 0..2 {
                    let e = ws.output()[i * 2 + k] - t[k];
                    loss += (e * e) as f64 / 32.0;
                    d[i * 2 + k] = 2.0 * e / 32.0;
                }
            }
            mlp.backward_dense(&mut ws, &d, &mut g);
            opt.step(&mut mlp, &g, 1.0);
            last = loss;
        }
        assert!(last < 0.02, "loss after 400 steps {last}");
    }
}

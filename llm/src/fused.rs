//! Fused CPU kernels, with their gradients, for the two row-wise operations that dominated
//! training: the causal softmax of the attention scores and the cross-entropy of the
//! logits.
//!
//! candle's differentiable versions are compositions of elementwise and reduction
//! operations (scale, mask add, max, subtract, exp, sum, divide; then `log_softmax`,
//! gather, negate, weight), each a pass over a `[batch, heads, t, t]` tensor and a fresh
//! buffer, and as many again backwards. Here each is one pass forward and one backward.
//! candle's own fused `softmax_last_dim` has no gradient, so training could not use it.
//!
//! Only f32 on the CPU: [`causal_softmax`] and [`weighted_nll`] fall back to the composed
//! operations for any other dtype or device, so a caller never gets something else
//! silently. The tests compare values and gradients with the composed operations.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, DType, Device, Layout, Result, Shape, Tensor, D,
};
use rayon::prelude::*;
use std::sync::Arc;

/// Rows per parallel task: a row is t ≤ a few hundred floats, so a task below this is
/// mostly overhead.
const MIN_ROWS: usize = 64;

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d.as_slice(),
        _ => candle_core::bail!("{what}: expected f32 values"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: expected a contiguous tensor"),
    }
}

fn cpu_f32(x: &Tensor) -> bool {
    x.dtype() == DType::F32 && matches!(x.device(), Device::Cpu)
}

/// The key count t of `[..., k·t, t]` scores (k query groups of t positions each).
fn key_len(shape: &Shape, what: &str) -> Result<usize> {
    match shape.dims() {
        [.., a, b] if *b > 0 && a % b == 0 => Ok(*b),
        _ => candle_core::bail!("{what}: expected [..., k·t, t] scores, got {shape:?}"),
    }
}

/// `softmax(scale · x + causal mask)` over the last dimension of `[..., k·t, t]` attention
/// scores (k query heads sharing a key head, each t queries): the query of row r is at
/// position r mod t and attends to keys 0..=(r mod t); the rest get 0. Differentiable.
pub fn causal_softmax(x: &Tensor, scale: f64) -> Result<Tensor> {
    let t = key_len(x.shape(), "causal_softmax")?;
    if !cpu_f32(x) {
        return composed_causal_softmax(x, scale, t);
    }
    x.contiguous()?.apply_op1(CausalSoftmax {
        scale: scale as f32,
        t,
    })
}

/// [`causal_softmax`] from candle's differentiable operations: the path for other dtypes
/// and devices, and the tests' reference.
fn composed_causal_softmax(x: &Tensor, scale: f64, t: usize) -> Result<Tensor> {
    let mut mask = vec![0f32; t * t];
    for i in 0..t {
        for j in i + 1..t {
            mask[i * t + j] = f32::NEG_INFINITY;
        }
    }
    let rows = x.dim(D::Minus2)?;
    let mask = Tensor::from_vec(mask, (1, t, t), x.device())?
        .to_dtype(x.dtype())?
        .broadcast_as((rows / t, t, t))?
        .reshape((rows, t))?;
    let s = (x * scale)?.broadcast_add(&mask)?;
    candle_nn::ops::softmax(&s, D::Minus1)
}

struct CausalSoftmax {
    scale: f32,
    t: usize,
}

impl CustomOp1 for CausalSoftmax {
    fn name(&self) -> &'static str {
        "causal-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "causal_softmax")?;
        let t = self.t;
        let scale = self.scale;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(t)
            .zip(x.par_chunks(t))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(r, (yr, xr))| {
                let n = r % t + 1;
                let max = xr[..n]
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &v| m.max(v * scale));
                let mut sum = 0f32;
                for (o, &v) in yr[..n].iter_mut().zip(&xr[..n]) {
                    let e = (v * scale - max).exp();
                    *o = e;
                    sum += e;
                }
                let inv = 1.0 / sum;
                for o in &mut yr[..n] {
                    *o *= inv;
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = res.contiguous()?.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &CausalSoftmaxGrad {
                scale: self.scale,
                t: self.t,
            },
        )?;
        Ok(Some(g))
    }
}

/// `dx = scale · y ⊙ (g − Σ_j g_j y_j)` per row, from the softmax `y` and its gradient `g`
/// (the masked entries have y = 0 and so get 0).
struct CausalSoftmaxGrad {
    scale: f32,
    t: usize,
}

impl CustomOp2 for CausalSoftmaxGrad {
    fn name(&self) -> &'static str {
        "causal-softmax-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = contiguous_f32(s1, l1, "causal_softmax grad (y)")?;
        let g = contiguous_f32(s2, l2, "causal_softmax grad (g)")?;
        if y.len() != g.len() {
            candle_core::bail!(
                "causal_softmax grad: {} values against {}",
                y.len(),
                g.len()
            );
        }
        let t = self.t;
        let scale = self.scale;
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(t)
            .zip(y.par_chunks(t).zip(g.par_chunks(t)))
            .enumerate()
            .with_min_len(MIN_ROWS)
            .for_each(|(r, (dr, (yr, gr)))| {
                let n = r % t + 1;
                let dot: f32 = yr[..n].iter().zip(&gr[..n]).map(|(a, b)| a * b).sum();
                for ((o, &yv), &gv) in dr[..n].iter_mut().zip(&yr[..n]).zip(&gr[..n]) {
                    *o = scale * yv * (gv - dot);
                }
            });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// `−w_i · log softmax(logits_i)[target_i]` for every row of `[n, vocab]` logits: the
/// per-row weighted negative log-likelihood, shape `[n]`. Differentiable in `logits`.
pub fn weighted_nll(logits: &Tensor, targets: &[u32], weights: &[f32]) -> Result<Tensor> {
    let (n, v) = logits.dims2()?;
    if targets.len() != n || weights.len() != n {
        candle_core::bail!(
            "weighted_nll: {n} rows of logits against {} targets and {} weights",
            targets.len(),
            weights.len()
        );
    }
    if let Some(&bad) = targets.iter().find(|&&t| t as usize >= v) {
        candle_core::bail!("weighted_nll: target {bad} outside the vocabulary of {v}");
    }
    if !cpu_f32(logits) {
        return composed_weighted_nll(logits, targets, weights);
    }
    let rows = Arc::new(NllRows {
        targets: targets.to_vec(),
        weights: weights.to_vec(),
        vocab: v,
    });
    logits.contiguous()?.apply_op1(WeightedNll(rows))
}

/// [`weighted_nll`] from candle's differentiable operations: the path for other dtypes and
/// devices, and the tests' reference.
fn composed_weighted_nll(logits: &Tensor, targets: &[u32], weights: &[f32]) -> Result<Tensor> {
    let (dev, n) = (logits.device(), targets.len());
    let tg = Tensor::from_slice(targets, n, dev)?;
    let w = Tensor::from_slice(weights, n, dev)?.to_dtype(logits.dtype())?;
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let picked = logp.gather(&tg.unsqueeze(1)?, 1)?.squeeze(1)?;
    picked.neg()? * w
}

struct NllRows {
    targets: Vec<u32>,
    weights: Vec<f32>,
    vocab: usize,
}

struct WeightedNll(Arc<NllRows>);

/// The log-sum-exp of a row.
fn logsumexp(row: &[f32]) -> f32 {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let sum: f32 = row.iter().map(|&v| (v - max).exp()).sum();
    max + sum.ln()
}

impl CustomOp1 for WeightedNll {
    fn name(&self) -> &'static str {
        "weighted-nll"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "weighted_nll")?;
        let r = &self.0;
        let out: Vec<f32> = x
            .par_chunks(r.vocab)
            .zip(r.targets.par_iter().zip(r.weights.par_iter()))
            .with_min_len(MIN_ROWS)
            .map(|(row, (&t, &w))| w * (logsumexp(row) - row[t as usize]))
            .collect();
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = arg
            .contiguous()?
            .apply_op2_no_bwd(&grad_res.contiguous()?, &WeightedNllGrad(self.0.clone()))?;
        Ok(Some(g))
    }
}

/// `d logits_ij = g_i · w_i · (softmax(logits_i)_j − [j = target_i])`.
struct WeightedNllGrad(Arc<NllRows>);

impl CustomOp2 for WeightedNllGrad {
    fn name(&self) -> &'static str {
        "weighted-nll-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "weighted_nll grad (logits)")?;
        let g = contiguous_f32(s2, l2, "weighted_nll grad (g)")?;
        let r = &self.0;
        if g.len() != r.targets.len() || x.len() != g.len() * r.vocab {
            candle_core::bail!(
                "weighted_nll grad: {} logits and {} gradients for {} rows of {}",
                x.len(),
                g.len(),
                r.targets.len(),
                r.vocab
            );
        }
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(r.vocab)
            .zip(x.par_chunks(r.vocab))
            .zip(
                g.par_iter()
                    .zip(r.targets.par_iter().zip(r.weights.par_iter())),
            )
            .with_min_len(MIN_ROWS)
            .for_each(|((dr, xr), (&gi, (&t, &w)))| {
                let lse = logsumexp(xr);
                let c = gi * w;
                for (o, &v) in dr.iter_mut().zip(xr) {
                    *o = c * (v - lse).exp();
                }
                dr[t as usize] -= c;
            });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn composed_softmax(x: &Tensor, scale: f64) -> Tensor {
        composed_causal_softmax(x, scale, x.dim(D::Minus1).unwrap()).unwrap()
    }

    /// The largest `|a − b| / max(1, |b|)`: the absolute difference where values are at
    /// most 1 (probabilities), the relative one above (an f32 loss of 50 has an ulp of
    /// 4e-6, so an absolute bound there would ask for less than one).
    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        let a: Vec<f32> = a
            .flatten_all()
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1()
            .unwrap();
        let b: Vec<f32> = b
            .flatten_all()
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
            .fold(0.0, f32::max)
    }

    /// Normal values with standard deviation `std`, the same for a seed on every run.
    fn normal<S: Into<Shape>>(shape: S, std: f64, seed: u64) -> Tensor {
        let shape = shape.into();
        let mut rng = hvacrl_schema::Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..shape.elem_count())
            .map(|_| (rng.normal() * std) as f32)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn causal_softmax_and_its_gradient_equal_the_composed_operations() {
        for seed in 0..8 {
            check_causal_softmax(seed);
        }
    }

    fn check_causal_softmax(seed: u64) {
        // 2 × 3 × 7 × 7 scores with large values (the max subtraction matters), and a
        // weighting of the output so that the gradient is not trivially zero.
        let x = normal((2, 3, 7, 7), 12.0, seed);
        let w = normal((2, 3, 7, 7), 1.0, seed + 100);
        let scale = 0.37;
        let xv = Var::from_tensor(&x).unwrap();
        let fused = causal_softmax(xv.as_tensor(), scale).unwrap();
        let composed = composed_softmax(xv.as_tensor(), scale);
        assert!(max_diff(&fused, &composed) < 1e-6, "seed {seed}");
        // Masked entries are exactly 0, rows sum to 1.
        let v: Vec<f32> = fused.flatten_all().unwrap().to_vec1().unwrap();
        for (r, row) in v.chunks(7).enumerate() {
            let i = r % 7;
            assert!(row[i + 1..].iter().all(|&p| p == 0.0), "row {r}: {row:?}");
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6, "row {r}");
        }
        let gf = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gc = (composed * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let (gf, gc) = (gf.get(&xv).unwrap(), gc.get(&xv).unwrap());
        assert!(max_diff(gf, gc) < 1e-5, "seed {seed}: {}", max_diff(gf, gc));
        assert!(
            gc.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.1
        );
    }

    #[test]
    fn causal_softmax_takes_strided_and_grouped_scores_and_refuses_ragged_ones() {
        let dev = Device::Cpu;
        let x = normal((2, 5, 5), 1.0, 1);
        let xt = x.transpose(1, 2).unwrap();
        let a = causal_softmax(&xt, 1.0).unwrap();
        let b = composed_softmax(&xt.contiguous().unwrap(), 1.0);
        assert!(max_diff(&a, &b) < 1e-6);
        // Two query groups over the same 5 keys: each group is masked as one.
        let g = normal((3, 10, 5), 1.0, 2);
        let a = causal_softmax(&g, 0.5).unwrap();
        let b = composed_softmax(&g.reshape((3, 2, 5, 5)).unwrap(), 0.5)
            .reshape((3, 10, 5))
            .unwrap();
        assert!(max_diff(&a, &b) < 1e-6);
        let bad = Tensor::zeros((2, 4, 5), DType::F32, &dev).unwrap();
        let e = causal_softmax(&bad, 1.0).unwrap_err().to_string();
        assert!(e.contains("[..., k·t, t]"), "{e}");
    }

    #[test]
    fn weighted_nll_and_its_gradient_equal_log_softmax_and_gather() {
        for seed in 0..8 {
            check_weighted_nll(seed);
        }
    }

    fn check_weighted_nll(seed: u64) {
        let (n, v) = (70, 11);
        let x = normal((n, v), 5.0, seed);
        let targets: Vec<u32> = (0..n as u32).map(|i| (i * 7) % v as u32).collect();
        let weights: Vec<f32> = (0..n)
            .map(|i| {
                if i % 5 == 0 {
                    0.0
                } else {
                    1.0 + i as f32 / 10.0
                }
            })
            .collect();
        let xv = Var::from_tensor(&x).unwrap();
        let fused = weighted_nll(xv.as_tensor(), &targets, &weights).unwrap();
        let composed = composed_weighted_nll(xv.as_tensor(), &targets, &weights).unwrap();
        assert!(
            max_diff(&fused, &composed) < 1e-5,
            "seed {seed}: {}",
            max_diff(&fused, &composed)
        );
        let gf = fused.sum_all().unwrap().backward().unwrap();
        let gc = composed.sum_all().unwrap().backward().unwrap();
        let (gf, gc) = (gf.get(&xv).unwrap(), gc.get(&xv).unwrap());
        assert!(max_diff(gf, gc) < 1e-5, "seed {seed}: {}", max_diff(gf, gc));
    }

    #[test]
    fn other_dtypes_take_the_composed_operations_with_the_same_values() {
        let x = normal((2, 6, 3), 2.0, 3);
        let a = causal_softmax(&x, 0.8).unwrap();
        let b = causal_softmax(&x.to_dtype(DType::F64).unwrap(), 0.8).unwrap();
        assert_eq!(b.dtype(), DType::F64);
        assert!(max_diff(&a, &b.to_dtype(DType::F32).unwrap()) < 1e-6);
        let l = normal((4, 5), 2.0, 4);
        let (t, w) = ([0u32, 4, 2, 1], [1.0f32, 0.5, 0.0, 2.0]);
        let a = weighted_nll(&l, &t, &w).unwrap();
        let b = weighted_nll(&l.to_dtype(DType::F64).unwrap(), &t, &w).unwrap();
        assert_eq!(b.dtype(), DType::F64);
        assert!(max_diff(&a, &b.to_dtype(DType::F32).unwrap()) < 1e-5);
    }

    #[test]
    fn weighted_nll_refuses_a_target_outside_the_vocabulary_and_a_length_mismatch() {
        let x = Tensor::zeros((3, 4), DType::F32, &Device::Cpu).unwrap();
        let e = weighted_nll(&x, &[0, 4, 1], &[1.0; 3])
            .unwrap_err()
            .to_string();
        assert!(e.contains("target 4 outside the vocabulary of 4"), "{e}");
        let e = weighted_nll(&x, &[0, 1], &[1.0; 3])
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 rows of logits against 2 targets"), "{e}");
    }
}

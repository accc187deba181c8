//! Training the language model with candle's autograd: next-token cross-entropy on every
//! token (pretraining) or on the answer tokens only (supervised fine-tuning, the paper's
//! recipe), AdamW, linear warm-up then cosine decay, gradient-norm clipping at 1.0 (the
//! Hugging Face trainer's default), validation loss at every epoch's end.
//!
//! Only the variables handed in reach the optimiser: for LoRA these are the adapters
//! ([`super::lora::attach`]); the base weights are plain tensors and stay frozen.

use std::time::Instant;

use candle_core::{backprop::GradStore, DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use hvacrl_schema::Rng;
use serde::Serialize;

use super::corpus::Example;
use super::model::{Llama, LlmError, NamedVars, Result};

/// Which tokens the loss covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LossOn {
    /// Every token after BOS (language-model pretraining).
    All,
    /// The answer only (supervised fine-tuning).
    Target,
}

/// A training run's settings.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub epochs: usize,
    /// Sequences per optimiser step (the paper's effective batch 16).
    pub batch: usize,
    pub learning_rate: f64,
    pub warmup_steps: usize,
    pub weight_decay: f64,
    pub max_grad_norm: f64,
    pub loss_on: LossOn,
    pub seed: u64,
}

/// One point of the learning curve.
#[derive(Clone, Debug, Serialize)]
pub struct CurvePoint {
    pub step: usize,
    pub epoch: f64,
    pub learning_rate: f64,
    pub train_loss: f64,
    /// At epoch ends.
    pub val_loss: Option<f64>,
    pub tokens_per_s: f64,
}

/// The learning rate at `step` of `total`: linear warm-up, then cosine to zero.
pub fn cosine_lr(base: f64, step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1);
    let progress = ((step - warmup) as f64 / span as f64).min(1.0);
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// A padded batch: inputs `[b, t]`; the flat positions the loss weighs (`rows`), their
/// next-token targets and weights.
struct Batch {
    inputs: Tensor,
    rows: Tensor,
    targets: Vec<u32>,
    weights: Vec<f32>,
    weight_sum: f64,
    tokens: usize,
}

fn make_batch(examples: &[&Example], loss_on: LossOn, dev: &Device) -> Result<Batch> {
    let t = examples
        .iter()
        .map(|e| e.prompt.len() + e.target.len() - 1)
        .max()
        .unwrap_or(1)
        .max(1);
    let b = examples.len();
    // Right padding: causal attention keeps it from every real position and no loss
    // weighs it, so any id in every vocabulary (0) serves.
    let mut inputs = vec![0u32; b * t];
    let (mut rows, mut targets, mut weights) = (Vec::new(), Vec::new(), Vec::new());
    let mut tokens = 0;
    for (r, e) in examples.iter().enumerate() {
        let seq = e.tokens();
        let n = seq.len() - 1;
        tokens += n;
        for j in 0..n {
            inputs[r * t + j] = seq[j];
            let on = match loss_on {
                LossOn::All => true,
                LossOn::Target => j + 1 >= e.prompt.len(),
            };
            if on {
                rows.push((r * t + j) as u32);
                targets.push(seq[j + 1]);
                weights.push(1f32);
            }
        }
    }
    if rows.is_empty() {
        return Err(LlmError::Invalid(
            "a training batch with no token to learn (empty answers?)".into(),
        ));
    }
    let weight_sum = weights.iter().map(|&w| w as f64).sum();
    let n = rows.len();
    Ok(Batch {
        inputs: Tensor::from_vec(inputs, (b, t), dev)?,
        rows: Tensor::from_vec(rows, n, dev)?,
        targets,
        weights,
        weight_sum,
        tokens,
    })
}

fn batch_loss(model: &Llama, batch: &Batch, dropout: Option<&mut Rng>) -> Result<Tensor> {
    let logits = model.forward_train_rows(&batch.inputs, Some(&batch.rows), dropout)?;
    let nll = super::fused::weighted_nll(&logits, &batch.targets, &batch.weights)?.sum_all()?;
    Ok((nll / batch.weight_sum.max(1.0))?)
}

/// Mean loss over `examples` (no dropout, no gradient).
pub fn evaluate_loss(
    model: &Llama,
    examples: &[Example],
    batch: usize,
    loss_on: LossOn,
) -> Result<f64> {
    let dev = Device::Cpu;
    let (mut sum, mut weight) = (0f64, 0f64);
    for chunk in examples.chunks(batch.max(1)) {
        let refs: Vec<&Example> = chunk.iter().collect();
        let b = make_batch(&refs, loss_on, &dev)?;
        let l = batch_loss(model, &b, None)?.to_scalar::<f32>()? as f64;
        sum += l * b.weight_sum;
        weight += b.weight_sum;
    }
    Ok(if weight > 0.0 { sum / weight } else { f64::NAN })
}

fn clip(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = sq.sqrt();
    if max_norm > 0.0 && norm > max_norm {
        let s = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.get(v) {
                let scaled = g.affine(s, 0.0)?;
                grads.insert(v, scaled);
            }
        }
    }
    Ok(norm)
}

/// Train `vars` of `model` on `train`; validation loss on `val` after every epoch.
/// `on_point` sees every step's point; `on_epoch(epoch, val_loss)` runs after each epoch
/// (the caller saves there, so a crash loses at most one epoch).
pub fn train(
    model: &Llama,
    vars: &NamedVars,
    train: &[Example],
    val: &[Example],
    opts: &TrainOptions,
    on_point: &mut dyn FnMut(&CurvePoint),
    on_epoch: &mut dyn FnMut(usize, Option<f64>) -> Result<()>,
) -> Result<Vec<CurvePoint>> {
    if train.is_empty() {
        return Err(LlmError::Invalid("no training examples".into()));
    }
    if opts.batch == 0 || opts.epochs == 0 {
        return Err(LlmError::Invalid("batch and epochs must be > 0".into()));
    }
    let dev = Device::Cpu;
    let var_list: Vec<Var> = vars.iter().map(|(_, v)| v.clone()).collect();
    let mut opt = AdamW::new(
        var_list.clone(),
        ParamsAdamW {
            lr: opts.learning_rate,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: opts.weight_decay,
        },
    )?;
    let steps_per_epoch = train.len().div_ceil(opts.batch);
    let total = steps_per_epoch * opts.epochs;
    let mut rng = Rng::seed_from_u64(opts.seed);
    let mut drop_rng = Rng::derive(opts.seed, 0x64726f70);
    let mut curve = Vec::with_capacity(total);
    let mut step = 0;
    for epoch in 0..opts.epochs {
        let mut order: Vec<usize> = (0..train.len()).collect();
        for i in (1..order.len()).rev() {
            let j = rng.below(i as u64 + 1) as usize;
            order.swap(i, j);
        }
        for (k, chunk) in order.chunks(opts.batch).enumerate() {
            let t0 = Instant::now();
            let refs: Vec<&Example> = chunk.iter().map(|&i| &train[i]).collect();
            let batch = make_batch(&refs, opts.loss_on, &dev)?;
            let lr = cosine_lr(opts.learning_rate, step, opts.warmup_steps, total);
            opt.set_learning_rate(lr);
            let loss = batch_loss(model, &batch, Some(&mut drop_rng))?;
            let mut grads = loss.backward()?;
            clip(&mut grads, &var_list, opts.max_grad_norm)?;
            opt.step(&grads)?;
            let train_loss = loss.to_scalar::<f32>()? as f64;
            if !train_loss.is_finite() {
                return Err(LlmError::Invalid(format!(
                    "training diverged at step {step} (loss {train_loss}); lower the learning rate"
                )));
            }
            step += 1;
            let last = k + 1 == steps_per_epoch;
            let val_loss = if last && !val.is_empty() {
                Some(evaluate_loss(model, val, opts.batch, opts.loss_on)?)
            } else {
                None
            };
            let p = CurvePoint {
                step,
                epoch: epoch as f64 + (k + 1) as f64 / steps_per_epoch as f64,
                learning_rate: lr,
                train_loss,
                val_loss,
                tokens_per_s: batch.tokens as f64 / t0.elapsed().as_secs_f64().max(1e-9),
            };
            on_point(&p);
            curve.push(p);
            if last {
                on_epoch(epoch + 1, val_loss)?;
            }
        }
    }
    Ok(curve)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::corpus::Task;
    use crate::lora::{attach, LoraConfig};
    use crate::model::LlamaConfig;

    fn cfg() -> LlamaConfig {
        let mut c = LlamaConfig::embedded(crate::tokenizer::VOCAB_SIZE);
        c.hidden_size = 32;
        c.intermediate_size = 48;
        c.num_hidden_layers = 2;
        c.max_position_embeddings = 64;
        c
    }

    /// A toy task: the answer repeats the prompt's last token twice.
    fn toy(n: usize, seed: u64) -> Vec<Example> {
        let mut rng = Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let a = 65 + rng.below(8) as u32;
                let b = 65 + rng.below(8) as u32;
                Example {
                    task: Task::Mask,
                    prompt: vec![256, b, a, 61],
                    target: vec![a, a, 257],
                }
            })
            .collect()
    }

    fn opts(loss_on: LossOn, lr: f64) -> TrainOptions {
        TrainOptions {
            epochs: 6,
            batch: 16,
            learning_rate: lr,
            warmup_steps: 10,
            weight_decay: 0.0,
            max_grad_norm: 1.0,
            loss_on,
            seed: 1,
        }
    }

    #[test]
    fn cosine_schedule_warms_up_then_decays_to_zero() {
        assert!((cosine_lr(1.0, 0, 10, 100) - 0.1).abs() < 1e-12);
        assert!((cosine_lr(1.0, 9, 10, 100) - 1.0).abs() < 1e-12);
        assert!((cosine_lr(1.0, 55, 10, 100) - 0.5).abs() < 1e-12);
        assert!(cosine_lr(1.0, 100, 10, 100).abs() < 1e-12);
    }

    #[test]
    fn pretraining_learns_a_toy_copy_task() {
        let (m, vars) = Llama::init(cfg(), 7).unwrap();
        let data = toy(400, 2);
        let val = toy(64, 3);
        let before = evaluate_loss(&m, &val, 16, LossOn::Target).unwrap();
        let curve = train(
            &m,
            &vars,
            &data,
            &val,
            &opts(LossOn::All, 3e-3),
            &mut |_| {},
            &mut |_, _| Ok(()),
        )
        .unwrap();
        let after = evaluate_loss(&m, &val, 16, LossOn::Target).unwrap();
        assert_eq!(curve.len(), 6 * 25);
        assert!(curve.last().unwrap().val_loss.is_some());
        assert!(before > 4.0 && after < 0.5 * before, "{before} -> {after}");
    }

    #[test]
    fn lora_finetuning_moves_only_the_adapters() {
        let (mut m, _) = Llama::init(cfg(), 7).unwrap();
        let base_q = m.layers[0].q_proj.weight.to_vec2::<f32>().unwrap();
        let base_e = m.embed_tokens.to_vec2::<f32>().unwrap();
        let vars = attach(&mut m, &LoraConfig::all_projections(4, 8.0, 0.05), 1).unwrap();
        assert!(vars.iter().all(|(n, _)| n.contains(".lora_")));
        let data = toy(200, 4);
        let before = evaluate_loss(&m, &data, 16, LossOn::Target).unwrap();
        let mut o = opts(LossOn::Target, 1e-2);
        o.epochs = 4;
        train(&m, &vars, &data, &[], &o, &mut |_| {}, &mut |_, _| Ok(())).unwrap();
        let after = evaluate_loss(&m, &data, 16, LossOn::Target).unwrap();
        assert!(after < before, "{before} -> {after}");
        assert_eq!(m.layers[0].q_proj.weight.to_vec2::<f32>().unwrap(), base_q);
        assert_eq!(m.embed_tokens.to_vec2::<f32>().unwrap(), base_e);
        let b = m.layers[0].q_proj.lora.as_ref().unwrap().b.abs().unwrap();
        assert!(b.sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    }
}

//! The inference engine: the same Llama decoder as [`super::model`], run by hand-written
//! f32 kernels for the CPU so that a mask costs milliseconds.
//!
//! Why not candle on this path: at the embedded model's size (d = 64–128) a candle forward
//! pass is dominated by per-op allocation and by the attention it materialises
//! (`[batch, heads, t, s]` scores, the broadcast mask, libm `expf`), about 4 GFLOP/s on
//! two cores. Here the projections are fused (q|k|v, gate|up) and run as one faer GEMM
//! each over the whole chunk; attention runs per (row, head) over a slot-major key cache
//! (`K` stored transposed, `[head_dim × capacity]`) as two small GEMMs (scores, then
//! probabilities × values) with the causal and padding mask applied in between and a
//! polynomial `exp`. The
//! weights are the candle model's (Hugging Face layout, LoRA merged); a test checks the
//! logits against candle's at every step, batched and left-padded.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use hvacrl_schema::math::exp_nonpos;
use rayon::prelude::*;

use super::model::{Llama, LlmError, Proj, Result};

struct ELayer {
    /// `[(d + 2·kv) × d]` row-major: q, k, v rows stacked.
    wqkv: Vec<f32>,
    /// `[d × d]`.
    wo: Vec<f32>,
    /// `[2f × d]`: gate rows then up rows.
    wgu: Vec<f32>,
    /// `[d × f]`.
    wdown: Vec<f32>,
    ln1: Vec<f32>,
    ln2: Vec<f32>,
    /// Biases in the same layouts (empty where the projections have none).
    bqkv: Vec<f32>,
    bo: Vec<f32>,
    bgu: Vec<f32>,
    bdown: Vec<f32>,
}

/// The decoder's weights in the engine's layout.
pub struct Engine {
    d: usize,
    h: usize,
    kvh: usize,
    hd: usize,
    f: usize,
    vocab: usize,
    eps: f32,
    max_pos: usize,
    embed: Vec<f32>,
    layers: Vec<ELayer>,
    norm: Vec<f32>,
    /// `[vocab × d]`.
    head: Vec<f32>,
    cos: Vec<f32>,
    sin: Vec<f32>,
}

/// Keys and values of a batch, preallocated (`capacity` slots per row).
pub struct EngineCache {
    batch: usize,
    cap: usize,
    len: usize,
    /// `[layer][row][kv head][head_dim][slot]`.
    k: Vec<f32>,
    /// `[layer][row][kv head][slot][head_dim]`.
    v: Vec<f32>,
    valid: Vec<bool>,
    next_pos: Vec<u32>,
}

impl EngineCache {
    /// Rows.
    pub fn batch(&self) -> usize {
        self.batch
    }
    /// Slots written.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Nothing written.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// A constant prompt prefix's keys and values (one row), computed once.
pub struct EnginePrefix {
    len: usize,
    /// `[layer][kv head][head_dim][len]`.
    k: Vec<f32>,
    /// `[layer][kv head][len][head_dim]`.
    v: Vec<f32>,
    /// The prefix's tokens.
    pub tokens: Vec<u32>,
}

impl EnginePrefix {
    /// Tokens in the prefix.
    pub fn len(&self) -> usize {
        self.len
    }
    /// Empty prefix.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

fn to_vec(t: &candle_core::Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

fn par_for(flops: usize) -> Par {
    let n = rayon::current_num_threads();
    if n > 1 && flops > 400_000 {
        Par::rayon(n)
    } else {
        Par::Seq
    }
}

/// `out[n × o] (+)= x[n × i] · wᵀ`, `w` row-major `[o × i]`.
fn gemm(out: &mut [f32], x: &[f32], w: &[f32], n: usize, i: usize, o: usize, acc: bool) {
    let xm = MatRef::from_column_major_slice(x, i, n);
    let wt = MatRef::from_column_major_slice(w, i, o);
    let om = MatMut::from_column_major_slice_mut(out, o, n);
    let accum = if acc { Accum::Add } else { Accum::Replace };
    matmul(om, accum, wt.transpose(), xm, 1.0, par_for(n * i * o));
}

/// Add `bias` to every row of `out` (rows of `bias.len()`); nothing when it is empty.
fn add_bias(out: &mut [f32], bias: &[f32]) {
    if bias.is_empty() {
        return;
    }
    for row in out.chunks_exact_mut(bias.len()) {
        for (o, b) in row.iter_mut().zip(bias) {
            *o += b;
        }
    }
}

fn rms_norm(out: &mut [f32], x: &[f32], g: &[f32], d: usize, eps: f32) {
    for (o, x) in out.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
        let ms = x.iter().map(|v| v * v).sum::<f32>() / d as f32;
        let r = 1.0 / (ms + eps).sqrt();
        for ((o, x), g) in o.iter_mut().zip(x).zip(g) {
            *o = x * r * g;
        }
    }
}

fn silu_mul(g: f32, u: f32) -> f32 {
    let s = if g >= 0.0 {
        1.0 / (1.0 + exp_nonpos(-g))
    } else {
        let e = exp_nonpos(g);
        e / (1.0 + e)
    };
    g * s * u
}

/// One attention call: the `t` queries of one row and head (query `i` at slot
/// `start + i`; `q` rows `q_stride` apart) over the cached keys `kt` (`[hd × cap]`) and
/// values `v` (`[cap × hd]`), skipping invalid (padding) slots.
#[derive(Clone, Copy)]
struct Attention<'a> {
    q: &'a [f32],
    q_stride: usize,
    kt: &'a [f32],
    v: &'a [f32],
    valid: &'a [bool],
    cap: usize,
    start: usize,
    t: usize,
    hd: usize,
    scale: f32,
}

/// Slots per register block of the score kernel.
const LANES: usize = 16;
/// Queries per register block.
const QB: usize = 4;

/// Causal attention of one row and head ([`Attention`]); output `[t × hd]`.
/// Register-blocked: 4 queries × 16 slots of scores stay in registers while the head
/// dimension is swept, then probabilities × values 4 queries × 16 dims at a time.
fn attend(a: &Attention, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            return unsafe { attend_avx512(a, out) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above).
            return unsafe { attend_avx2(a, out) };
        }
    }
    attend_impl(a, out)
}

/// [`attend_impl`] compiled for AVX-512 (runtime-dispatched: the crate's baseline target is
/// plain x86-64, whose SSE2 code ran these loops 4–8× slower).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn attend_avx512(a: &Attention, out: &mut [f32]) {
    attend_impl(a, out)
}

/// [`attend_impl`] compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_avx2(a: &Attention, out: &mut [f32]) {
    attend_impl(a, out)
}

#[inline(always)]
fn attend_impl(a: &Attention, out: &mut [f32]) {
    let Attention {
        q,
        q_stride,
        kt,
        v,
        valid,
        cap,
        start,
        t,
        hd,
        scale,
    } = *a;
    let sl = start + t;
    let slb = sl.div_ceil(LANES) * LANES;
    let tp = t.div_ceil(QB) * QB;
    // this head's queries, pre-scaled, padded to whole query blocks
    let mut ql = vec![0f32; tp * hd];
    for i in 0..t {
        for e in 0..hd {
            ql[i * hd + e] = q[i * q_stride + e] * scale;
        }
    }
    let mut sc = vec![0f32; QB * slb];
    for i0 in (0..t).step_by(QB) {
        let nq = QB.min(t - i0);
        let last = start + i0 + nq - 1;
        let nblk = (last + 1).div_ceil(LANES);
        let qb = &ql[i0 * hd..(i0 + QB) * hd];
        for sb in 0..nblk {
            let s0 = sb * LANES;
            let mut acc = [[0f32; LANES]; QB];
            for e in 0..hd {
                let kv = kt[e * cap + s0..e * cap + s0 + LANES]
                    .try_into()
                    .expect("cache capacity is a multiple of LANES");
                rank1_update(&mut acc, kv, |qi| qb[qi * hd + e]);
            }
            for (qi, a) in acc.iter().enumerate() {
                sc[qi * slb + s0..qi * slb + s0 + LANES].copy_from_slice(a);
            }
        }
        // softmax per query over its valid slots up to itself
        for qi in 0..QB {
            let row = &mut sc[qi * slb..qi * slb + nblk * LANES];
            if qi >= nq {
                row.fill(0.0);
                continue;
            }
            let qs = start + i0 + qi;
            if !valid[qs] {
                // a padding query sees only itself (its output is never used)
                row.fill(0.0);
                row[qs] = 1.0;
                continue;
            }
            for (s, ok) in row[..=qs].iter_mut().zip(&valid[..=qs]) {
                if !*ok {
                    *s = f32::NEG_INFINITY;
                }
            }
            let mx = max_lanes(&row[..=qs]);
            for s in &mut row[..=qs] {
                *s = exp_nonpos(*s - mx);
            }
            let inv = 1.0 / sum_lanes(&row[..=qs]);
            for s in &mut row[..=qs] {
                *s *= inv;
            }
            row[qs + 1..].fill(0.0);
        }
        // probabilities × values
        let ns = last + 1;
        for e0 in (0..hd).step_by(LANES) {
            let w = LANES.min(hd - e0);
            let mut acc = [[0f32; LANES]; QB];
            if w == LANES {
                for s in 0..ns {
                    let vv = v[s * hd + e0..s * hd + e0 + LANES]
                        .try_into()
                        .expect("LANES values");
                    rank1_update(&mut acc, vv, |qi| sc[qi * slb + s]);
                }
            } else {
                for s in 0..ns {
                    for qi in 0..QB {
                        let p = sc[qi * slb + s];
                        for l in 0..w {
                            acc[qi][l] += p * v[s * hd + e0 + l];
                        }
                    }
                }
            }
            for (qi, a) in acc.iter().enumerate().take(nq) {
                out[(i0 + qi) * hd + e0..(i0 + qi) * hd + e0 + w].copy_from_slice(&a[..w]);
            }
        }
    }
}

/// One step of a register block: `acc[qi][l] += c(qi) · row[l]` for the `QB` queries.
#[inline(always)]
fn rank1_update(acc: &mut [[f32; LANES]; QB], row: &[f32; LANES], c: impl Fn(usize) -> f32) {
    for (qi, a) in acc.iter_mut().enumerate() {
        let cq = c(qi);
        for l in 0..LANES {
            a[l] += cq * row[l];
        }
    }
}

/// Sum with 16 partial sums (vectorises without fast-math).
#[inline(always)]
fn sum_lanes(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for l in 0..LANES {
            acc[l] += c[l];
        }
    }
    acc.iter().sum::<f32>() + it.remainder().iter().sum::<f32>()
}

/// Maximum with 16 partial maxima.
#[inline(always)]
fn max_lanes(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for l in 0..LANES {
            acc[l] = acc[l].max(c[l]);
        }
    }
    it.remainder()
        .iter()
        .chain(acc.iter())
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v))
}

/// Check a chunk for [`Engine::forward`]: `tokens` row-major for `b` rows with one pad
/// count each, room in the cache, ids inside the vocabulary. Returns the chunk length per
/// row.
fn check_chunk(
    tokens: &[u32],
    pad: &[usize],
    b: usize,
    start: usize,
    cap: usize,
    vocab: usize,
) -> Result<usize> {
    if b == 0 || tokens.is_empty() || !tokens.len().is_multiple_of(b) || pad.len() != b {
        return Err(LlmError::Invalid(format!(
            "forward pass: {} tokens and {} pads for {b} rows",
            tokens.len(),
            pad.len()
        )));
    }
    let t = tokens.len() / b;
    if start + t > cap {
        return Err(LlmError::Invalid(format!(
            "KV cache full: {start} + {t} slots exceed its capacity {cap}"
        )));
    }
    if let Some(&bad) = tokens.iter().find(|&&x| x as usize >= vocab) {
        return Err(LlmError::Invalid(format!(
            "token id {bad} outside the vocabulary of {vocab}"
        )));
    }
    Ok(t)
}

impl Engine {
    /// Take the candle model's weights (LoRA adapters merged in on the way).
    pub fn from_model(model: &Llama) -> Result<Engine> {
        let mut m = model.clone();
        m.merge_lora()?;
        let c = &m.cfg;
        let (d, h, kvh, hd, f) = (
            c.hidden_size,
            c.num_attention_heads,
            c.kv_heads(),
            c.head_dim(),
            c.intermediate_size,
        );
        let mut layers = Vec::with_capacity(m.layers.len());
        for l in &m.layers {
            let mut wqkv = to_vec(&l.q_proj.weight)?;
            wqkv.extend(to_vec(&l.k_proj.weight)?);
            wqkv.extend(to_vec(&l.v_proj.weight)?);
            let mut wgu = to_vec(&l.gate_proj.weight)?;
            wgu.extend(to_vec(&l.up_proj.weight)?);
            let biases = |ps: &[&Proj]| -> Result<Vec<f32>> {
                let mut v = Vec::new();
                for p in ps {
                    if let Some(b) = &p.bias {
                        v.extend(to_vec(b)?);
                    }
                }
                Ok(v)
            };
            layers.push(ELayer {
                wqkv,
                wo: to_vec(&l.o_proj.weight)?,
                wgu,
                wdown: to_vec(&l.down_proj.weight)?,
                ln1: to_vec(&l.input_layernorm)?,
                ln2: to_vec(&l.post_attention_layernorm)?,
                bqkv: biases(&[&l.q_proj, &l.k_proj, &l.v_proj])?,
                bo: biases(&[&l.o_proj])?,
                bgu: biases(&[&l.gate_proj, &l.up_proj])?,
                bdown: biases(&[&l.down_proj])?,
            });
        }
        let (cos, sin) = m.rope();
        let (cos, sin) = (to_vec(cos)?, to_vec(sin)?);
        Ok(Engine {
            d,
            h,
            kvh,
            hd,
            f,
            vocab: c.vocab_size,
            eps: c.rms_norm_eps as f32,
            max_pos: c.max_position_embeddings,
            embed: to_vec(&m.embed_tokens)?,
            head: to_vec(m.lm_head.as_ref().unwrap_or(&m.embed_tokens))?,
            norm: to_vec(&m.norm)?,
            layers,
            cos,
            sin,
        })
    }

    /// Vocabulary size.
    pub fn vocab_size(&self) -> usize {
        self.vocab
    }

    /// Longest sequence (positions).
    pub fn max_positions(&self) -> usize {
        self.max_pos
    }

    /// An empty cache of `batch` rows × `cap` slots, each row starting with `prefix`.
    pub fn new_cache(
        &self,
        batch: usize,
        cap: usize,
        prefix: Option<&EnginePrefix>,
    ) -> Result<EngineCache> {
        let p = prefix.map_or(0, |p| p.len);
        if cap < p || cap > self.max_pos {
            return Err(LlmError::Invalid(format!(
                "cache of {cap} slots: must hold the {p}-token prefix and stay within the \
                 model's {} positions",
                self.max_pos
            )));
        }
        // Capacity rounded up to whole blocks of the attention kernel (the extra slots stay
        // zero and are never valid).
        let cap = cap.div_ceil(LANES) * LANES;
        let (nl, kvh, hd) = (self.layers.len(), self.kvh, self.hd);
        let block = hd * cap;
        let mut k = vec![0f32; nl * batch * kvh * block];
        let mut v = vec![0f32; nl * batch * kvh * block];
        if let Some(pre) = prefix {
            for l in 0..nl {
                for r in 0..batch {
                    for j in 0..kvh {
                        let dst = ((l * batch + r) * kvh + j) * block;
                        let src = (l * kvh + j) * hd * p;
                        for e in 0..hd {
                            k[dst + e * cap..dst + e * cap + p]
                                .copy_from_slice(&pre.k[src + e * p..src + (e + 1) * p]);
                        }
                        v[dst..dst + p * hd].copy_from_slice(&pre.v[src..src + p * hd]);
                    }
                }
            }
        }
        let mut valid = vec![false; batch * cap];
        for r in 0..batch {
            valid[r * cap..r * cap + p].fill(true);
        }
        Ok(EngineCache {
            batch,
            cap,
            len: p,
            k,
            v,
            valid,
            next_pos: vec![p as u32; batch],
        })
    }

    /// Run a constant prefix once and keep its keys and values.
    pub fn prefix(&self, tokens: &[u32]) -> Result<EnginePrefix> {
        let p = tokens.len();
        let mut cache = self.new_cache(1, p.max(1), None)?;
        if p > 0 {
            self.forward(&mut cache, tokens, &[0])?;
        }
        let (nl, kvh, hd, cap) = (self.layers.len(), self.kvh, self.hd, cache.cap);
        let mut k = Vec::with_capacity(nl * kvh * hd * p);
        let mut v = Vec::with_capacity(nl * kvh * hd * p);
        for l in 0..nl {
            for j in 0..kvh {
                let base = (l * kvh + j) * hd * cap;
                for e in 0..hd {
                    k.extend_from_slice(&cache.k[base + e * cap..base + e * cap + p]);
                }
                v.extend_from_slice(&cache.v[base..base + p * hd]);
            }
        }
        Ok(EnginePrefix {
            len: p,
            k,
            v,
            tokens: tokens.to_vec(),
        })
    }

    /// Feed `tokens.len() / batch` slots to every row (row-major), the first `pad[r]` of row
    /// `r` being left padding; return each row's last-slot logits, `[batch × vocab]`.
    pub fn forward(
        &self,
        cache: &mut EngineCache,
        tokens: &[u32],
        pad: &[usize],
    ) -> Result<Vec<f32>> {
        let b = cache.batch;
        let (start, cap) = (cache.len, cache.cap);
        let t = check_chunk(tokens, pad, b, start, cap, self.vocab)?;
        let (d, h, kvh, hd, f) = (self.d, self.h, self.kvh, self.hd, self.f);
        let n = b * t;
        let half = hd / 2;
        // positions and validity
        let mut pos = vec![0u32; n];
        for r in 0..b {
            for i in pad[r].min(t)..t {
                pos[r * t + i] = cache.next_pos[r];
                cache.valid[r * cap + start + i] = true;
                cache.next_pos[r] += 1;
            }
            if cache.next_pos[r] as usize > self.max_pos {
                return Err(LlmError::Invalid(format!(
                    "row {r} runs past the model's {} positions",
                    self.max_pos
                )));
            }
        }
        let mut x = vec![0f32; n * d];
        for (xr, &tok) in x.chunks_exact_mut(d).zip(tokens) {
            xr.copy_from_slice(&self.embed[tok as usize * d..(tok as usize + 1) * d]);
        }
        let qkv_w = d + 2 * kvh * hd;
        let mut hn = vec![0f32; n * d];
        let mut qkv = vec![0f32; n * qkv_w];
        let mut heads = vec![0f32; b * h * t * hd];
        let mut y = vec![0f32; n * d];
        let mut gu = vec![0f32; n * 2 * f];
        let mut act = vec![0f32; n * f];
        let scale = 1.0 / (hd as f32).sqrt();
        let block = hd * cap;
        for (li, l) in self.layers.iter().enumerate() {
            rms_norm(&mut hn, &x, &l.ln1, d, self.eps);
            gemm(&mut qkv, &hn, &l.wqkv, n, d, qkv_w, false);
            add_bias(&mut qkv, &l.bqkv);
            // rotary embeddings on q and k heads
            for (row, &p) in qkv.chunks_exact_mut(qkv_w).zip(&pos) {
                let cs = &self.cos[p as usize * half..(p as usize + 1) * half];
                let sn = &self.sin[p as usize * half..(p as usize + 1) * half];
                for hh in 0..h + kvh {
                    let v = &mut row[hh * hd..(hh + 1) * hd];
                    for e in 0..half {
                        let (a, c) = (v[e], v[e + half]);
                        v[e] = a * cs[e] - c * sn[e];
                        v[e + half] = c * cs[e] + a * sn[e];
                    }
                }
            }
            // write keys (transposed) and values into the cache
            let lbase = li * b * kvh * block;
            for r in 0..b {
                for i in 0..t {
                    let row = &qkv[(r * t + i) * qkv_w..(r * t + i + 1) * qkv_w];
                    let s = start + i;
                    for j in 0..kvh {
                        let base = lbase + (r * kvh + j) * block;
                        let kk = &row[d + j * hd..d + (j + 1) * hd];
                        let vv = &row[d + kvh * hd + j * hd..d + kvh * hd + (j + 1) * hd];
                        for e in 0..hd {
                            cache.k[base + e * cap + s] = kk[e];
                        }
                        cache.v[base + s * hd..base + (s + 1) * hd].copy_from_slice(vv);
                    }
                }
            }
            // attention per (row, query head), into heads[r][hh][i][e]
            let kc = &cache.k[lbase..lbase + b * kvh * block];
            let vc = &cache.v[lbase..lbase + b * kvh * block];
            let valid = &cache.valid;
            let qkv_ref = &qkv;
            let work = b * h * t * (start + t) * hd;
            let task = |(idx, out): (usize, &mut [f32])| {
                let (r, hh) = (idx / h, idx % h);
                let j = hh / (h / kvh);
                let a = Attention {
                    q: &qkv_ref[r * t * qkv_w + hh * hd..],
                    q_stride: qkv_w,
                    kt: &kc[(r * kvh + j) * block..(r * kvh + j + 1) * block],
                    v: &vc[(r * kvh + j) * block..(r * kvh + j + 1) * block],
                    valid: &valid[r * cap..(r + 1) * cap],
                    cap,
                    start,
                    t,
                    hd,
                    scale,
                };
                attend(&a, out);
            };
            if work > 200_000 && rayon::current_num_threads() > 1 {
                heads.par_chunks_mut(t * hd).enumerate().for_each(task);
            } else {
                heads.chunks_mut(t * hd).enumerate().for_each(task);
            }
            for r in 0..b {
                for hh in 0..h {
                    for i in 0..t {
                        let src = &heads[((r * h + hh) * t + i) * hd..][..hd];
                        y[(r * t + i) * d + hh * hd..][..hd].copy_from_slice(src);
                    }
                }
            }
            gemm(&mut x, &y, &l.wo, n, d, d, true);
            add_bias(&mut x, &l.bo);
            rms_norm(&mut hn, &x, &l.ln2, d, self.eps);
            gemm(&mut gu, &hn, &l.wgu, n, d, 2 * f, false);
            add_bias(&mut gu, &l.bgu);
            for (a, g) in act.chunks_exact_mut(f).zip(gu.chunks_exact(2 * f)) {
                for k in 0..f {
                    a[k] = silu_mul(g[k], g[f + k]);
                }
            }
            gemm(&mut x, &act, &l.wdown, n, f, d, true);
            add_bias(&mut x, &l.bdown);
        }
        cache.len = start + t;
        let mut last = vec![0f32; b * d];
        for r in 0..b {
            last[r * d..(r + 1) * d].copy_from_slice(&x[(r * t + t - 1) * d..(r * t + t) * d]);
        }
        let mut lastn = vec![0f32; b * d];
        rms_norm(&mut lastn, &last, &self.norm, d, self.eps);
        let mut logits = vec![0f32; b * self.vocab];
        gemm(&mut logits, &lastn, &self.head, b, d, self.vocab, false);
        Ok(logits)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lora::{attach, LoraConfig};
    use crate::model::tests::{tiny_cfg, train_logits};
    use crate::model::LlamaConfig;
    use candle_core::Tensor;

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{i}: {x} vs {y}");
        }
    }

    /// Rows of different lengths, left-padded behind a prefix, then fed in chunks of 2 and
    /// 1 tokens: each row's logits are candle's full forward pass over that row alone.
    #[test]
    fn engine_equals_candle_batched_left_padded_chunked_with_prefix_and_lora() {
        for tied in [false, true] {
            let cfg = LlamaConfig {
                hidden_size: 32,
                intermediate_size: 40,
                vocab_size: 50,
                ..tiny_cfg(tied)
            };
            let (mut m, _) = Llama::init(cfg, 4).unwrap();
            let vars = attach(&mut m, &LoraConfig::all_projections(2, 4.0, 0.0), 5).unwrap();
            for (name, v) in &vars {
                if name.contains("lora_B") {
                    let n = v.elem_count();
                    let data: Vec<f32> = (0..n).map(|i| ((i * 7919) % 13) as f32 * 0.01).collect();
                    v.set(&Tensor::from_vec(data, v.shape(), &candle_core::Device::Cpu).unwrap())
                        .unwrap();
                }
            }
            let e = Engine::from_model(&m).unwrap();
            let prefix = [3u32, 1, 4, 1, 5];
            let ep = e.prefix(&prefix).unwrap();
            let rows: [&[u32]; 3] = [&[9, 2, 6, 5], &[3], &[5, 8]];
            let mut toks = Vec::new();
            let mut pads = Vec::new();
            for r in &rows {
                pads.push(4 - r.len());
                toks.extend(std::iter::repeat_n(0, 4 - r.len()));
                toks.extend_from_slice(r);
            }
            let mut seqs: Vec<Vec<u32>> = rows.iter().map(|r| [&prefix[..], r].concat()).collect();
            let check = |got: &[f32], seqs: &[Vec<u32>]| {
                for (r, s) in seqs.iter().enumerate() {
                    let want = train_logits(&m, s);
                    close(&got[r * 50..(r + 1) * 50], want.last().unwrap());
                }
            };
            let mut ec = e.new_cache(3, 20, Some(&ep)).unwrap();
            check(&e.forward(&mut ec, &toks, &pads).unwrap(), &seqs);
            let steps: [&[u32]; 3] = [&[7, 8, 9, 1, 2, 3], &[4, 4, 4, 0, 0, 0], &[6, 0, 2]];
            for step in steps {
                for (s, new) in seqs.iter_mut().zip(step.chunks(step.len() / 3)) {
                    s.extend_from_slice(new);
                }
                check(&e.forward(&mut ec, step, &[0; 3]).unwrap(), &seqs);
            }
            assert_eq!(ec.len(), 5 + 4 + 2 + 2 + 1);
            assert!(
                e.forward(&mut ec, &[60, 1, 1], &[0; 3]).is_err(),
                "id beyond vocab"
            );
        }
    }
}

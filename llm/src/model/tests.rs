//! Tests of the model: the forward pass against Hugging Face reference loops, biases, and
//! the Hugging Face directory round trip (cached decoding is tested with the engine).

use super::*;

pub(crate) fn tiny_cfg(tied: bool) -> LlamaConfig {
    LlamaConfig {
        hidden_size: 16,
        intermediate_size: 24,
        num_hidden_layers: 2,
        num_attention_heads: 4,
        num_key_value_heads: Some(2),
        vocab_size: 40,
        rms_norm_eps: 1e-5,
        rope_theta: Some(10_000.0),
        max_position_embeddings: 64,
        tie_word_embeddings: tied,
        hidden_act: "silu".into(),
        model_type: Some("llama".into()),
        architectures: vec![],
        ..LlamaConfig::embedded(0)
    }
}

fn mat(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_vec2::<f32>().unwrap()
}

/// Hugging Face `modeling_llama` written out with loops: RMSNorm, rotate-half rope,
/// repeat_kv grouped-query attention, SwiGLU. Logits of every position.
fn reference_logits(m: &Llama, ids: &[u32]) -> Vec<Vec<f32>> {
    let c = &m.cfg;
    let (d, h, kvh, hd) = (
        c.hidden_size,
        c.num_attention_heads,
        c.kv_heads(),
        c.head_dim(),
    );
    let t = ids.len();
    let emb = mat(&m.embed_tokens);
    let lin = |w: &Vec<Vec<f32>>, x: &[f32]| -> Vec<f32> {
        w.iter()
            .map(|row| row.iter().zip(x).map(|(a, b)| a * b).sum())
            .collect()
    };
    let rms = |x: &[f32], g: &[f32]| -> Vec<f32> {
        let ms = x.iter().map(|v| v * v).sum::<f32>() / x.len() as f32;
        let r = 1.0 / (ms + c.rms_norm_eps as f32).sqrt();
        x.iter().zip(g).map(|(v, g)| v * r * g).collect()
    };
    let inv_freq = c.rope().unwrap().inv_freq(hd);
    let rope = |x: &mut [f32], p: usize| {
        let half = hd / 2;
        let orig = x.to_vec();
        for i in 0..hd {
            let inv = inv_freq[i % half];
            let (s, co) = ((p as f64 * inv).sin() as f32, (p as f64 * inv).cos() as f32);
            let rot = if i < half {
                -orig[i + half]
            } else {
                orig[i - half]
            };
            x[i] = orig[i] * co + rot * s;
        }
    };
    let mut xs: Vec<Vec<f32>> = ids.iter().map(|&i| emb[i as usize].clone()).collect();
    for l in &m.layers {
        let g1 = l.input_layernorm.to_vec1::<f32>().unwrap();
        let g2 = l.post_attention_layernorm.to_vec1::<f32>().unwrap();
        let (wq, wk, wv, wo) = (
            mat(&l.q_proj.weight),
            mat(&l.k_proj.weight),
            mat(&l.v_proj.weight),
            mat(&l.o_proj.weight),
        );
        let (wg, wu, wd) = (
            mat(&l.gate_proj.weight),
            mat(&l.up_proj.weight),
            mat(&l.down_proj.weight),
        );
        let hn: Vec<Vec<f32>> = xs.iter().map(|x| rms(x, &g1)).collect();
        let mut q: Vec<Vec<f32>> = hn.iter().map(|x| lin(&wq, x)).collect();
        let mut k: Vec<Vec<f32>> = hn.iter().map(|x| lin(&wk, x)).collect();
        let v: Vec<Vec<f32>> = hn.iter().map(|x| lin(&wv, x)).collect();
        for p in 0..t {
            for hh in 0..h {
                rope(&mut q[p][hh * hd..(hh + 1) * hd], p);
            }
            for hh in 0..kvh {
                rope(&mut k[p][hh * hd..(hh + 1) * hd], p);
            }
        }
        let mut out = vec![vec![0f32; d]; t];
        for hh in 0..h {
            let kv = hh / (h / kvh);
            for i in 0..t {
                let scores: Vec<f32> = (0..=i)
                    .map(|j| {
                        (0..hd)
                            .map(|e| q[i][hh * hd + e] * k[j][kv * hd + e])
                            .sum::<f32>()
                            / (hd as f32).sqrt()
                    })
                    .collect();
                let mx = scores.iter().cloned().fold(f32::MIN, f32::max);
                let ex: Vec<f32> = scores.iter().map(|s| (s - mx).exp()).collect();
                let z: f32 = ex.iter().sum();
                for (j, e) in ex.iter().enumerate() {
                    for f in 0..hd {
                        out[i][hh * hd + f] += e / z * v[j][kv * hd + f];
                    }
                }
            }
        }
        for i in 0..t {
            let o = lin(&wo, &out[i]);
            for e in 0..d {
                xs[i][e] += o[e];
            }
            let hn = rms(&xs[i], &g2);
            let gt = lin(&wg, &hn);
            let up = lin(&wu, &hn);
            let a: Vec<f32> = gt
                .iter()
                .zip(&up)
                .map(|(g, u)| g / (1.0 + (-g).exp()) * u)
                .collect();
            let dn = lin(&wd, &a);
            for e in 0..d {
                xs[i][e] += dn[e];
            }
        }
    }
    let gn = m.norm.to_vec1::<f32>().unwrap();
    let head = mat(m.head());
    xs.iter().map(|x| lin(&head, &rms(x, &gn))).collect()
}

/// With `attention_bias` and `mlp_bias` every projection has a `[out]` bias, counted by
/// `parameters()`, saved and loaded back, and a bias changes the logits.
#[test]
fn biases_are_counted_saved_and_applied() {
    let mut cfg = tiny_cfg(false);
    cfg.attention_bias = true;
    cfg.mlp_bias = true;
    let (m, vars) = Llama::init(cfg.clone(), 4).unwrap();
    let total: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    assert_eq!(cfg.parameters(), total);
    assert!(vars.iter().any(|(n, _)| n.ends_with("mlp.down_proj.bias")));
    let ids = Tensor::from_slice(&[1u32, 2, 3], (1, 3), &Device::Cpu).unwrap();
    let before = m.forward_train(&ids, None).unwrap().flatten_all().unwrap();
    let mut shifted = m.clone();
    let b = shifted.layers[1].v_proj.bias.as_ref().unwrap();
    shifted.layers[1].v_proj.bias = Some(b.affine(1.0, 0.5).unwrap());
    let after = shifted
        .forward_train(&ids, None)
        .unwrap()
        .flatten_all()
        .unwrap();
    let diff = (before - after).unwrap().abs().unwrap().max(0).unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() > 1e-4);
    let dir = std::env::temp_dir().join(format!("hvacrl-bias-{}", std::process::id()));
    shifted.save_dir(&dir).unwrap();
    let back = Llama::load_dir(&dir).unwrap();
    assert_eq!(back.cfg, shifted.cfg);
    let x = back
        .forward_train(&ids, None)
        .unwrap()
        .flatten_all()
        .unwrap();
    let y = shifted
        .forward_train(&ids, None)
        .unwrap()
        .flatten_all()
        .unwrap();
    assert_eq!(x.to_vec1::<f32>().unwrap(), y.to_vec1::<f32>().unwrap());
    std::fs::remove_dir_all(&dir).ok();
}

fn close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{i}: {x} vs {y}");
    }
}

/// Logits of every position of `ids` alone (candle's full forward pass).
pub(crate) fn train_logits(m: &Llama, ids: &[u32]) -> Vec<Vec<f32>> {
    let t = Tensor::from_slice(ids, (1, ids.len()), &Device::Cpu).unwrap();
    let l = m.forward_train(&t, None).unwrap();
    l.squeeze(0).unwrap().to_vec2::<f32>().unwrap()
}

#[test]
fn forward_matches_hugging_face_reference_loops() {
    for tied in [false, true] {
        let (m, _) = Llama::init(tiny_cfg(tied), 3).unwrap();
        let ids = [1u32, 7, 3, 39, 0, 12, 5];
        let want = reference_logits(&m, &ids);
        let got = train_logits(&m, &ids);
        for (g, w) in got.iter().zip(&want) {
            close(g, w, 1e-4);
        }
    }
}

#[test]
fn hugging_face_directory_round_trip_and_clear_errors() {
    let dir = std::env::temp_dir().join(format!("hvacrl-llama-{}", std::process::id()));
    let (m, _) = Llama::init(tiny_cfg(false), 11).unwrap();
    m.save_dir(&dir).unwrap();
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["num_key_value_heads"], 2);
    assert_eq!(cfg["model_type"], "llama");
    let back = Llama::load_dir(&dir).unwrap();
    let ids = [3u32, 1, 4, 1, 5];
    assert_eq!(train_logits(&m, &ids), train_logits(&back, &ids));
    // HF names, bf16 weights load too (converted to f32)
    let mut t = m.named_tensors();
    assert!(t.contains_key("model.layers.1.mlp.down_proj.weight"));
    assert!(t.contains_key("lm_head.weight"));
    let bf: HashMap<String, Tensor> = t
        .iter()
        .map(|(k, v)| (k.clone(), v.to_dtype(DType::BF16).unwrap()))
        .collect();
    save_safetensors(&bf, &dir.join("model.safetensors")).unwrap();
    let back = Llama::load_dir(&dir).unwrap();
    close(
        &train_logits(&back, &ids)[4],
        &train_logits(&m, &ids)[4],
        0.05,
    );
    // a mis-shaped tensor is named
    t.insert(
        "model.norm.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    let err = Llama::from_tensors(tiny_cfg(false), &t, "x")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.norm.weight") && err.contains("[16]"),
        "{err}"
    );
    t.remove("model.layers.0.self_attn.k_proj.weight");
    let err = Llama::from_tensors(tiny_cfg(false), &t, "x")
        .unwrap_err()
        .to_string();
    assert!(err.contains("k_proj") && err.contains("missing"), "{err}");
    let mut bad = tiny_cfg(false);
    bad.rope_scaling = Some(serde_json::json!({"rope_type": "llama3"}));
    assert!(bad.validate().unwrap_err().contains("rope_scaling"));
    std::fs::remove_dir_all(&dir).ok();
}

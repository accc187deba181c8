//! Checkpoints: networks (and optionally optimizer moments) in safetensors, with JSON
//! metadata stored in the safetensors header under the key `hvacrl`.
//!
//! Tensor names follow candle-nn / Hugging Face `Linear` (`<prefix>.<layer>.weight` of
//! shape `[out, in]`, `<prefix>.<layer>.bias`), so a Q-network loads in candle with a
//! `VarBuilder` as a stack of `Linear`s. The normaliser is `<prefix>.norm.mean` and
//! `<prefix>.norm.inv_std`. Files are written to a temporary name and renamed, so a crash
//! mid-write leaves the previous checkpoint intact.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{de::DeserializeOwned, Serialize};

use crate::dqn::Normalizer;
use crate::nn::{Grads, Linear, Mlp};

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("checkpoint {path}: {message}")]
    Format { path: PathBuf, message: String },
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn fmt_err(path: &Path, message: impl Into<String>) -> CheckpointError {
    CheckpointError::Format {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Tensors to write: name → (shape, values).
#[derive(Default)]
pub struct TensorSet {
    tensors: Vec<(String, Vec<usize>, Vec<u8>)>,
}

fn bytes_of(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

impl TensorSet {
    pub fn new() -> TensorSet {
        TensorSet::default()
    }

    /// Add one f32 tensor.
    pub fn add(&mut self, name: impl Into<String>, shape: Vec<usize>, values: &[f32]) {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        self.tensors.push((name.into(), shape, bytes_of(values)));
    }

    /// Add an MLP's layers under `prefix`.
    pub fn add_mlp(&mut self, prefix: &str, mlp: &Mlp) {
        for (l, layer) in mlp.layers.iter().enumerate() {
            self.add(
                format!("{prefix}.{l}.weight"),
                vec![layer.n_out, layer.n_in],
                &layer.w,
            );
            self.add(format!("{prefix}.{l}.bias"), vec![layer.n_out], &layer.b);
        }
    }

    /// Add gradient-shaped buffers (optimizer moments) under `prefix`.
    pub fn add_grads(&mut self, prefix: &str, mlp: &Mlp, g: &Grads) {
        for (l, layer) in mlp.layers.iter().enumerate() {
            self.add(
                format!("{prefix}.{l}.weight"),
                vec![layer.n_out, layer.n_in],
                &g.w[l],
            );
            self.add(format!("{prefix}.{l}.bias"), vec![layer.n_out], &g.b[l]);
        }
    }

    /// Add a normaliser under `prefix`.
    pub fn add_norm(&mut self, prefix: &str, n: &Normalizer) {
        self.add(format!("{prefix}.norm.mean"), vec![n.mean.len()], &n.mean);
        self.add(
            format!("{prefix}.norm.inv_std"),
            vec![n.inv_std.len()],
            &n.inv_std,
        );
    }

    /// Write to `path` atomically, with `meta` as JSON in the header.
    pub fn save(&self, path: &Path, meta: &impl Serialize) -> Result<(), CheckpointError> {
        let json = serde_json::to_string(meta).map_err(|e| io_err(path, e))?;
        let views: Vec<(String, TensorView<'_>)> = self
            .tensors
            .iter()
            .map(|(n, s, d)| {
                TensorView::new(Dtype::F32, s.clone(), d)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| io_err(path, e))
            })
            .collect::<Result<_, _>>()?;
        let info = HashMap::from([("hvacrl".to_string(), json)]);
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        }
        let tmp = path.with_extension("safetensors.tmp");
        safetensors::tensor::serialize_to_file(views, Some(info), &tmp)
            .map_err(|e| io_err(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
    }
}

/// A checkpoint read back.
pub struct Loaded {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl Loaded {
    /// Read `path` (the whole file; checkpoints are tens of MB at most).
    pub fn open(path: &Path) -> Result<Loaded, CheckpointError> {
        let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
        SafeTensors::deserialize(&bytes)
            .map_err(|e| fmt_err(path, format!("not a safetensors file: {e}")))?;
        Ok(Loaded {
            path: path.to_path_buf(),
            bytes,
        })
    }

    fn st(&self) -> SafeTensors<'_> {
        // Validated in `open`.
        SafeTensors::deserialize(&self.bytes).expect("validated at open")
    }

    /// The JSON metadata.
    pub fn meta<T: DeserializeOwned>(&self) -> Result<T, CheckpointError> {
        let (_, md) = SafeTensors::read_metadata(&self.bytes)
            .map_err(|e| fmt_err(&self.path, e.to_string()))?;
        let json = md
            .metadata()
            .as_ref()
            .and_then(|m| m.get("hvacrl"))
            .ok_or_else(|| fmt_err(&self.path, "no `hvacrl` metadata in the header"))?;
        serde_json::from_str(json)
            .map_err(|e| fmt_err(&self.path, format!("metadata does not parse: {e}")))
    }

    /// Does the file hold tensor `name`?
    pub fn has(&self, name: &str) -> bool {
        self.st().tensor(name).is_ok()
    }

    /// One f32 tensor with its shape.
    pub fn tensor(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), CheckpointError> {
        let st = self.st();
        let t = st
            .tensor(name)
            .map_err(|_| fmt_err(&self.path, format!("tensor `{name}` is missing")))?;
        if t.dtype() != Dtype::F32 {
            return Err(fmt_err(
                &self.path,
                format!("tensor `{name}` is {:?}, expected F32", t.dtype()),
            ));
        }
        let v = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok((t.shape().to_vec(), v))
    }

    /// An MLP stored under `prefix` by [`TensorSet::add_mlp`].
    pub fn mlp(&self, prefix: &str) -> Result<Mlp, CheckpointError> {
        let mut layers = Vec::new();
        for l in 0.. {
            let wname = format!("{prefix}.{l}.weight");
            if !self.has(&wname) {
                break;
            }
            let (ws, w) = self.tensor(&wname)?;
            let (bs, b) = self.tensor(&format!("{prefix}.{l}.bias"))?;
            if ws.len() != 2 || bs != [ws[0]] {
                return Err(fmt_err(
                    &self.path,
                    format!("layer {prefix}.{l}: weight shape {ws:?} and bias shape {bs:?} do not form a Linear"),
                ));
            }
            if let Some(prev) = layers.last().map(|p: &Linear| p.n_out) {
                if prev != ws[1] {
                    return Err(fmt_err(
                        &self.path,
                        format!(
                            "layer {prefix}.{l} takes {} inputs but the layer before gives {prev}",
                            ws[1]
                        ),
                    ));
                }
            }
            layers.push(Linear {
                n_in: ws[1],
                n_out: ws[0],
                w,
                b,
            });
        }
        if layers.is_empty() {
            return Err(fmt_err(
                &self.path,
                format!("no layers under `{prefix}` (expected `{prefix}.0.weight`)"),
            ));
        }
        Ok(Mlp { layers })
    }

    /// Gradient-shaped buffers stored by [`TensorSet::add_grads`], checked against `mlp`.
    pub fn grads_into(&self, prefix: &str, g: &mut Grads) -> Result<(), CheckpointError> {
        for l in 0..g.w.len() {
            let (_, w) = self.tensor(&format!("{prefix}.{l}.weight"))?;
            let (_, b) = self.tensor(&format!("{prefix}.{l}.bias"))?;
            if w.len() != g.w[l].len() || b.len() != g.b[l].len() {
                return Err(fmt_err(
                    &self.path,
                    format!("{prefix}.{l}: shape does not match the network"),
                ));
            }
            g.w[l].copy_from_slice(&w);
            g.b[l].copy_from_slice(&b);
        }
        Ok(())
    }

    /// A normaliser stored by [`TensorSet::add_norm`].
    pub fn norm(&self, prefix: &str) -> Result<Normalizer, CheckpointError> {
        let (_, mean) = self.tensor(&format!("{prefix}.norm.mean"))?;
        let (_, inv_std) = self.tensor(&format!("{prefix}.norm.inv_std"))?;
        if mean.len() != hvacrl_schema::layout::OBS_DIM || inv_std.len() != mean.len() {
            return Err(fmt_err(
                &self.path,
                format!(
                    "normaliser has {} features, expected {}",
                    mean.len(),
                    hvacrl_schema::layout::OBS_DIM
                ),
            ));
        }
        Ok(Normalizer { mean, inv_std })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hvacrl_schema::Rng;

    #[derive(Serialize, serde::Deserialize, PartialEq, Debug)]
    struct Meta {
        algo: String,
        steps: u64,
    }

    #[test]
    fn round_trip_and_errors() {
        let dir = std::env::temp_dir().join(format!("hvacrl-ckpt-{}", std::process::id()));
        let path = dir.join("q.safetensors");
        let mlp = Mlp::new(&[130, 8, 5], &mut Rng::seed_from_u64(1));
        let mut set = TensorSet::new();
        set.add_mlp("online", &mlp);
        set.add_norm("online", &Normalizer::identity());
        let meta = Meta {
            algo: "masked-dqn".into(),
            steps: 42,
        };
        set.save(&path, &meta).expect("save");
        let l = Loaded::open(&path).expect("open");
        assert_eq!(l.mlp("online").expect("mlp"), mlp);
        assert_eq!(l.norm("online").expect("norm"), Normalizer::identity());
        assert_eq!(l.meta::<Meta>().expect("meta"), meta);
        let Err(e) = l.mlp("target") else {
            panic!("missing prefix is an error")
        };
        assert!(e.to_string().contains("target.0.weight"), "{e}");
        // A truncated file is refused naming the path.
        let bytes = std::fs::read(&path).expect("read");
        std::fs::write(&path, &bytes[..bytes.len() / 2]).expect("write");
        let Err(e) = Loaded::open(&path) else {
            panic!("truncated file accepted")
        };
        assert!(e.to_string().contains("q.safetensors"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

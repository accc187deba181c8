//! The mask cache (the paper's inference-efficiency section): a discretised state key maps
//! to the mask the model gave for it, so that a state the model has seen (or one within a
//! quantisation step of it) costs a hash lookup instead of a decode.
//!
//! - The key is the newest step of the window: zone temperatures and the outdoor
//!   temperature rounded to `[mask_service] cache_temp_step_c` / `cache_outdoor_step_c`,
//!   occupant counts to `cache_occupancy_step`, the previous fan levels exactly and the time
//!   of day to `cache_time_step_min`: everything the 1-step prompt shows the model.
//! - [`MaskCache::save`] / [`MaskCache::load`] keep it in a small binary file whose header
//!   names the quantisation and the model it was filled by; a file from another model or
//!   quantisation is refused with both named.
//! - [`CachedSource`] puts a cache in front of any [`MaskSource`]: hits answer at once,
//!   misses go to the model in one batch and are inserted.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::Instant;

use hvacrl_config::MaskServiceConfig;
use hvacrl_schema::layout::{self, ObsWindow};
use hvacrl_schema::N_ZONES;
use hvacrl_schema::{Mask, MaskSourceKind};
use serde::Serialize;

use crate::source::{MaskSource, MaskSourceError, TaggedMask};
use crate::stats::{Counter, Histogram, HistogramExport};

/// Values in a key: 7 temperatures, 7 occupancies, outdoor, 7 levels, time slot.
pub const KEY_LEN: usize = 3 * N_ZONES + 2;

/// A discretised state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct CacheKey(pub [i16; KEY_LEN]);

/// How states are discretised into keys.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Quantisation {
    /// Zone temperature step, °C.
    pub temp_step_c: f64,
    /// Occupant-count step, people.
    pub occupancy_step: f64,
    /// Outdoor temperature step, °C.
    pub outdoor_step_c: f64,
    /// Time-of-day step, minutes.
    pub time_step_min: f64,
    /// Whether the previous fan levels are part of the key.
    pub prev_levels: bool,
}

impl Quantisation {
    /// The quantisation the config names.
    pub fn from_config(cfg: &MaskServiceConfig) -> Quantisation {
        Quantisation {
            temp_step_c: cfg.cache_temp_step_c,
            occupancy_step: cfg.cache_occupancy_step,
            outdoor_step_c: cfg.cache_outdoor_step_c,
            time_step_min: cfg.cache_time_step_min,
            prev_levels: cfg.cache_key_prev_levels,
        }
    }

    /// The key of a window (its newest step).
    pub fn key(&self, obs: &ObsWindow) -> CacheKey {
        let f = layout::newest(obs);
        let q = |v: f32, step: f64| -> i16 {
            let x = (v as f64 / step).round();
            if x.is_nan() {
                i16::MIN
            } else {
                x.clamp(i16::MIN as f64 + 1.0, i16::MAX as f64) as i16
            }
        };
        let mut k = [0i16; KEY_LEN];
        for z in 0..N_ZONES {
            k[z] = q(f[layout::ZONE_TEMP.offset + z], self.temp_step_c);
            k[N_ZONES + z] = q(f[layout::OCCUPANCY.offset + z], self.occupancy_step);
            if self.prev_levels {
                k[2 * N_ZONES + 1 + z] = q(f[layout::PREV_LEVELS.offset + z], 1.0);
            }
        }
        k[2 * N_ZONES] = q(f[layout::OUTDOOR_TEMP.offset], self.outdoor_step_c);
        let (s, c) = (f[layout::TIME.offset], f[layout::TIME.offset + 1]);
        let minute =
            (s.atan2(c) as f64).rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU * 1440.0;
        k[KEY_LEN - 1] = ((minute / self.time_step_min).round() as i64
            % (1440.0 / self.time_step_min).round().max(1.0) as i64)
            as i16;
        CacheKey(k)
    }

    fn to_bytes(self) -> [u8; 40] {
        let mut b = [0u8; 40];
        for (i, v) in [
            self.temp_step_c,
            self.occupancy_step,
            self.outdoor_step_c,
            self.time_step_min,
        ]
        .into_iter()
        .enumerate()
        {
            b[i * 8..i * 8 + 8].copy_from_slice(&v.to_le_bytes());
        }
        b[32] = self.prev_levels as u8;
        b
    }

    fn from_bytes(b: &[u8; 40]) -> Quantisation {
        let f = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i * 8..i * 8 + 8]);
            f64::from_le_bytes(a)
        };
        Quantisation {
            temp_step_c: f(0),
            occupancy_step: f(1),
            outdoor_step_c: f(2),
            time_step_min: f(3),
            prev_levels: b[32] != 0,
        }
    }
}

/// FxHash-style hasher: keys are small fixed arrays, no adversary.
#[derive(Default)]
pub struct FxHasher(u64);

impl Hasher for FxHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut a = [0u8; 8];
            a[..chunk.len()].copy_from_slice(chunk);
            self.0 = (self.0.rotate_left(5) ^ u64::from_le_bytes(a))
                .wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }

    fn write_i16(&mut self, v: i16) {
        self.0 = (self.0.rotate_left(5) ^ v as u16 as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

type Map = HashMap<CacheKey, u32, BuildHasherDefault<FxHasher>>;

/// Why a cache file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// Reading or writing the file failed.
    #[error("mask cache {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not a mask cache or is damaged.
    #[error("mask cache {path}: {message}")]
    Format { path: PathBuf, message: String },
    /// The file was filled under another quantisation or by another model.
    #[error("mask cache {path} was built {theirs}, this service runs {ours}; rebuild it with `hvacrl mask warm-cache` or remove [mask_service] cache_file")]
    Mismatch {
        path: PathBuf,
        ours: String,
        theirs: String,
    },
}

/// Hit/miss counts and latencies of a cache.
#[derive(Debug, Default)]
pub struct CacheStats {
    /// Lookups answered from the cache.
    pub hits: Counter,
    /// Lookups that went to the model.
    pub misses: Counter,
    /// Time of one hit (key + lookup), per lookup.
    pub hit_latency: Histogram,
    /// Time of one batch of misses through the model, per batch.
    pub miss_batch_latency: Histogram,
}

/// A snapshot of [`CacheStats`] for reports.
#[derive(Clone, Debug, Serialize)]
pub struct CacheReport {
    /// Entries held.
    pub entries: usize,
    /// Hits.
    pub hits: u64,
    /// Misses.
    pub misses: u64,
    /// hits / (hits + misses), 0 when unused.
    pub hit_rate: f64,
    /// Per-hit latency.
    pub hit_latency: HistogramExport,
    /// Per-batch model latency on misses.
    pub miss_batch_latency: HistogramExport,
}

const MAGIC: &[u8; 8] = b"HVRLMC01";

/// A concurrent map from discretised states to masks.
pub struct MaskCache {
    quant: Quantisation,
    model_id: u64,
    model_name: String,
    map: RwLock<Map>,
    max_entries: usize,
    /// Counts and latencies.
    pub stats: CacheStats,
}

impl std::fmt::Debug for MaskCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MaskCache")
            .field("quant", &self.quant)
            .field("model", &self.model_name)
            .field("entries", &self.len())
            .finish()
    }
}

impl MaskCache {
    /// An empty cache for a model named `model_name` with version `model_id`.
    pub fn new(quant: Quantisation, model_name: &str, model_id: u64, max_entries: usize) -> Self {
        MaskCache {
            quant,
            model_id,
            model_name: model_name.to_string(),
            map: RwLock::new(Map::default()),
            max_entries: max_entries.max(1),
            stats: CacheStats::default(),
        }
    }

    /// The quantisation.
    pub fn quantisation(&self) -> Quantisation {
        self.quant
    }

    /// Entries held.
    pub fn len(&self) -> usize {
        self.map.read().map(|m| m.len()).unwrap_or(0)
    }

    /// Whether it holds nothing.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The key of a window under this cache's quantisation.
    pub fn key(&self, obs: &ObsWindow) -> CacheKey {
        self.quant.key(obs)
    }

    /// Look a key up without counting.
    pub fn peek(&self, key: &CacheKey) -> Option<Mask> {
        let m = self.map.read().ok()?;
        m.get(key)
            .map(|&bits| Mask::new(bits).unwrap_or(Mask::FULL))
    }

    /// Look a window up, counting the hit or miss and timing a hit.
    pub fn lookup(&self, obs: &ObsWindow) -> Option<Mask> {
        let t = Instant::now();
        let got = self.peek(&self.key(obs));
        match got {
            Some(_) => {
                self.stats.hit_latency.record(t.elapsed());
                self.stats.hits.add(1);
            }
            None => self.stats.misses.add(1),
        }
        got
    }

    /// Insert a mask (ignored once the cache holds `max_entries`).
    pub fn insert(&self, key: CacheKey, mask: Mask) {
        if let Ok(mut m) = self.map.write() {
            if m.len() < self.max_entries || m.contains_key(&key) {
                m.insert(key, mask.bits());
            }
        }
    }

    /// Counts and latencies so far.
    pub fn report(&self) -> CacheReport {
        let hits = self.stats.hits.get();
        let misses = self.stats.misses.get();
        CacheReport {
            entries: self.len(),
            hits,
            misses,
            hit_rate: if hits + misses > 0 {
                hits as f64 / (hits + misses) as f64
            } else {
                0.0
            },
            hit_latency: self.stats.hit_latency.export(),
            miss_batch_latency: self.stats.miss_batch_latency.export(),
        }
    }

    fn describe(quant: &Quantisation, name: &str, id: u64) -> String {
        format!(
            "by model {name} (version {id:#018x}) with steps temp {} °C, occupancy {}, outdoor {} °C, time {} min, previous levels {}",
            quant.temp_step_c,
            quant.occupancy_step,
            quant.outdoor_step_c,
            quant.time_step_min,
            if quant.prev_levels { "in the key" } else { "not in the key" }
        )
    }

    /// Write the cache to `path` (a temporary file, then a rename, so a crash never leaves
    /// half a cache).
    pub fn save(&self, path: &Path) -> Result<(), CacheError> {
        let io = |source| CacheError::Io {
            path: path.to_path_buf(),
            source,
        };
        let entries: Vec<(CacheKey, u32)> = match self.map.read() {
            Ok(m) => m.iter().map(|(k, v)| (*k, *v)).collect(),
            Err(_) => Vec::new(),
        };
        let mut buf = Vec::with_capacity(64 + entries.len() * (KEY_LEN * 2 + 4));
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&hvacrl_schema::schema_fingerprint().to_le_bytes());
        buf.extend_from_slice(&self.quant.to_bytes());
        buf.extend_from_slice(&self.model_id.to_le_bytes());
        let name = self.model_name.as_bytes();
        buf.extend_from_slice(&(name.len() as u32).to_le_bytes());
        buf.extend_from_slice(name);
        buf.extend_from_slice(&(entries.len() as u64).to_le_bytes());
        for (k, v) in &entries {
            for x in k.0 {
                buf.extend_from_slice(&x.to_le_bytes());
            }
            buf.extend_from_slice(&v.to_le_bytes());
        }
        let sum = hvacrl_schema::checksum64(&buf);
        buf.extend_from_slice(&sum.to_le_bytes());
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let tmp = path.with_extension("tmp");
        let mut f = std::fs::File::create(&tmp).map_err(io)?;
        f.write_all(&buf).map_err(io)?;
        f.sync_all().map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)?;
        Ok(())
    }

    /// Read a cache file and check that it was filled under `quant` by the model
    /// `model_name` / `model_id`.
    pub fn load(
        path: &Path,
        quant: Quantisation,
        model_name: &str,
        model_id: u64,
        max_entries: usize,
    ) -> Result<MaskCache, CacheError> {
        let mut buf = Vec::new();
        std::fs::File::open(path)
            .and_then(|mut f| f.read_to_end(&mut buf))
            .map_err(|source| CacheError::Io {
                path: path.to_path_buf(),
                source,
            })?;
        let bad = |message: String| CacheError::Format {
            path: path.to_path_buf(),
            message,
        };
        if buf.len() < 8 + 8 + 40 + 8 + 4 + 8 + 8 || &buf[..8] != MAGIC {
            return Err(bad(
                "not an hvacrl mask cache (bad magic or too short)".into()
            ));
        }
        let (body, tail) = buf.split_at(buf.len() - 8);
        let sum = u64::from_le_bytes(tail.try_into().map_err(|_| bad("short".into()))?);
        if sum != hvacrl_schema::checksum64(body) {
            return Err(bad("checksum mismatch: the file is damaged".into()));
        }
        let mut r = Reader { b: body, at: 8 };
        let fp = r.u64().ok_or_else(|| bad("truncated header".into()))?;
        if fp != hvacrl_schema::schema_fingerprint() {
            return Err(bad(format!(
                "written under schema fingerprint {fp:#018x}, this build has {:#018x}",
                hvacrl_schema::schema_fingerprint()
            )));
        }
        let qb: [u8; 40] = r
            .take(40)
            .and_then(|s| s.try_into().ok())
            .ok_or_else(|| bad("truncated header".into()))?;
        let their_quant = Quantisation::from_bytes(&qb);
        let their_id = r.u64().ok_or_else(|| bad("truncated header".into()))?;
        let name_len = r.u32().ok_or_else(|| bad("truncated header".into()))? as usize;
        let their_name = r
            .take(name_len)
            .map(|s| String::from_utf8_lossy(s).into_owned())
            .ok_or_else(|| bad("truncated header".into()))?;
        if their_quant != quant || their_id != model_id || their_name != model_name {
            return Err(CacheError::Mismatch {
                path: path.to_path_buf(),
                ours: Self::describe(&quant, model_name, model_id),
                theirs: Self::describe(&their_quant, &their_name, their_id),
            });
        }
        let n = r.u64().ok_or_else(|| bad("truncated header".into()))? as usize;
        let rec = KEY_LEN * 2 + 4;
        if r.b.len() - r.at != n.saturating_mul(rec) {
            return Err(bad(format!(
                "header says {n} entries, the file holds {} bytes of entries",
                r.b.len() - r.at
            )));
        }
        let cache = MaskCache::new(quant, model_name, model_id, max_entries.max(n));
        {
            let mut m = cache
                .map
                .write()
                .map_err(|_| bad("cache lock poisoned".into()))?;
            m.reserve(n);
            for _ in 0..n {
                let mut k = [0i16; KEY_LEN];
                for x in k.iter_mut() {
                    *x = r.i16().ok_or_else(|| bad("truncated entry".into()))?;
                }
                let bits = r.u32().ok_or_else(|| bad("truncated entry".into()))?;
                let mask = Mask::new(bits).map_err(|e| bad(format!("entry: {e}")))?;
                m.insert(CacheKey(k), mask.bits());
            }
        }
        Ok(cache)
    }
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.at..self.at.checked_add(n)?)?;
        self.at += n;
        Some(s)
    }
    fn u64(&mut self) -> Option<u64> {
        self.take(8)
            .map(|s| u64::from_le_bytes(s.try_into().unwrap_or([0; 8])))
    }
    fn u32(&mut self) -> Option<u32> {
        self.take(4)
            .map(|s| u32::from_le_bytes(s.try_into().unwrap_or([0; 4])))
    }
    fn i16(&mut self) -> Option<i16> {
        self.take(2)
            .map(|s| i16::from_le_bytes(s.try_into().unwrap_or([0; 2])))
    }
}

/// A cache in front of a model: hits answer from the cache (tagged `cache`), misses go to
/// the model in one batch (tagged with the model's kind) and are inserted.
pub struct CachedSource {
    model: Arc<dyn MaskSource>,
    cache: Arc<MaskCache>,
}

impl CachedSource {
    /// Put `cache` in front of `model`.
    pub fn new(model: Arc<dyn MaskSource>, cache: Arc<MaskCache>) -> CachedSource {
        CachedSource { model, cache }
    }

    /// The cache.
    pub fn cache(&self) -> &Arc<MaskCache> {
        &self.cache
    }

    /// The model behind it.
    pub fn model(&self) -> &Arc<dyn MaskSource> {
        &self.model
    }

    /// Ask the model for a batch of misses and insert its answers.
    pub fn fill(&self, batch: &[ObsWindow]) -> Vec<Result<TaggedMask, MaskSourceError>> {
        let t = Instant::now();
        let answers = self.model.masks_tagged(batch);
        self.cache.stats.miss_batch_latency.record(t.elapsed());
        for (o, a) in batch.iter().zip(&answers) {
            if let Ok((m, _)) = a {
                self.cache.insert(self.cache.key(o), *m);
            }
        }
        answers
    }
}

impl MaskSource for CachedSource {
    fn kind(&self) -> MaskSourceKind {
        MaskSourceKind::Cache
    }

    fn model_version(&self) -> u64 {
        self.model.model_version()
    }

    fn batches(&self) -> bool {
        self.model.batches()
    }

    fn mask(&self, obs: &ObsWindow) -> Result<Mask, MaskSourceError> {
        self.masks_tagged(std::slice::from_ref(obs))
            .pop()
            .unwrap_or(Err(MaskSourceError::Failed {
                source_name: "cache",
                message: "no output".into(),
            }))
            .map(|t| t.0)
    }

    fn masks(&self, batch: &[ObsWindow]) -> Vec<Result<Mask, MaskSourceError>> {
        self.masks_tagged(batch)
            .into_iter()
            .map(|r| r.map(|t| t.0))
            .collect()
    }

    fn lookup(&self, obs: &ObsWindow) -> Option<Mask> {
        self.cache.lookup(obs)
    }

    fn answer_misses(&self, batch: &[ObsWindow]) -> Vec<Result<TaggedMask, MaskSourceError>> {
        self.fill(batch)
    }

    fn masks_tagged(&self, batch: &[ObsWindow]) -> Vec<Result<TaggedMask, MaskSourceError>> {
        let mut out: Vec<Option<Result<TaggedMask, MaskSourceError>>> = batch
            .iter()
            .map(|o| self.cache.lookup(o).map(|m| Ok((m, MaskSourceKind::Cache))))
            .collect();
        let missing: Vec<usize> = (0..batch.len()).filter(|&i| out[i].is_none()).collect();
        if !missing.is_empty() {
            let obs: Vec<ObsWindow> = missing.iter().map(|&i| batch[i]).collect();
            let answers = self.fill(&obs);
            for (i, a) in missing.into_iter().zip(answers) {
                out[i] = Some(a);
            }
        }
        out.into_iter()
            .map(|o| {
                o.unwrap_or(Err(MaskSourceError::Failed {
                    source_name: "cache",
                    message: "no output".into(),
                }))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::FixedSource;
    use hvacrl_schema::layout::{OBS_DIM, STEP_DIM, WINDOW};

    fn quant() -> Quantisation {
        Quantisation {
            temp_step_c: 0.5,
            occupancy_step: 1.0,
            outdoor_step_c: 1.0,
            time_step_min: 60.0,
            prev_levels: true,
        }
    }

    fn obs(temp: f32, minute: f64) -> ObsWindow {
        let mut o = [0f32; OBS_DIM];
        let base = (WINDOW - 1) * STEP_DIM;
        for z in 0..N_ZONES {
            o[base + layout::ZONE_TEMP.offset + z] = temp + z as f32 * 0.5;
            o[base + layout::OCCUPANCY.offset + z] = (z % 3) as f32;
            o[base + layout::PREV_LEVELS.offset + z] = (z % 4) as f32;
        }
        o[base + layout::OUTDOOR_TEMP.offset] = 31.2;
        let phase = minute / 1440.0 * std::f64::consts::TAU;
        o[base + layout::TIME.offset] = phase.sin() as f32;
        o[base + layout::TIME.offset + 1] = phase.cos() as f32;
        o
    }

    #[test]
    fn keys_quantise_the_newest_step() {
        let q = quant();
        // Within a quarter step of the same grid point: same key.
        assert_eq!(q.key(&obs(25.1, 600.0)), q.key(&obs(24.9, 610.0)));
        // Half a degree apart: another key.
        assert_ne!(q.key(&obs(25.0, 600.0)), q.key(&obs(25.5, 600.0)));
        // Another hour: another key; midnight wraps to slot 0.
        assert_ne!(q.key(&obs(25.0, 600.0)), q.key(&obs(25.0, 720.0)));
        assert_eq!(q.key(&obs(25.0, 1439.0)).0[KEY_LEN - 1], 0);
        // NaN never panics and never matches a number.
        let mut n = obs(25.0, 600.0);
        n[(WINDOW - 1) * STEP_DIM] = f32::NAN;
        assert_ne!(q.key(&n), q.key(&obs(25.0, 600.0)));
    }

    #[test]
    fn cached_source_answers_misses_from_the_model_then_hits() {
        let m = Mask::from_zone_sets([0b0011; 7]).unwrap();
        let model: Arc<dyn MaskSource> = Arc::new(FixedSource(m));
        let cache = Arc::new(MaskCache::new(quant(), "fixed", 7, 1000));
        let src = CachedSource::new(model, cache.clone());
        let batch = [obs(25.0, 600.0), obs(26.0, 600.0), obs(25.1, 605.0)];
        let first = src.masks_tagged(&batch);
        assert!(first.iter().all(|r| r.as_ref().unwrap().0 == m));
        // The third is within a step of the first but was looked up before the fill.
        assert_eq!(cache.stats.misses.get(), 3);
        let second = src.masks_tagged(&batch);
        assert!(second
            .iter()
            .all(|r| r.as_ref().unwrap() == &(m, MaskSourceKind::Cache)));
        let rep = cache.report();
        assert_eq!((rep.hits, rep.misses, rep.entries), (3, 3, 2));
        assert!((rep.hit_rate - 0.5).abs() < 1e-12);
        assert_eq!(rep.hit_latency.summary.count, 3);
        assert_eq!(rep.miss_batch_latency.summary.count, 1);
    }

    #[test]
    fn files_round_trip_and_refuse_another_model_or_quantisation() {
        let dir = std::env::temp_dir().join(format!("hvacrl-cache-{}", std::process::id()));
        let path = dir.join("c.bin");
        let cache = MaskCache::new(quant(), "llm", 42, 1000);
        let m = Mask::from_zone_sets([0b0110; 7]).unwrap();
        cache.insert(quant().key(&obs(25.0, 600.0)), m);
        cache.insert(quant().key(&obs(27.0, 900.0)), Mask::FULL);
        cache.save(&path).unwrap();
        let back = MaskCache::load(&path, quant(), "llm", 42, 10).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back.peek(&quant().key(&obs(25.0, 600.0))), Some(m));

        let err = MaskCache::load(&path, quant(), "llm", 43, 10).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("0x000000000000002a") && msg.contains("0x000000000000002b"),
            "{msg}"
        );
        let mut q2 = quant();
        q2.temp_step_c = 0.25;
        let msg = MaskCache::load(&path, q2, "llm", 42, 10)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("temp 0.25") && msg.contains("temp 0.5"),
            "{msg}"
        );

        // A flipped byte is caught by the checksum.
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.len() - 12;
        bytes[at] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        let msg = MaskCache::load(&path, quant(), "llm", 42, 10)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("checksum"), "{msg}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

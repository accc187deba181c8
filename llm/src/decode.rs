//! Constrained, batched decoding: every output parses under the strict schema.
//!
//! Per batch row a [`Constraint`] (the output grammar) says what comes next: a forced run
//! of the JSON skeleton, a choice, or the end. The forced runs are fed to the model in
//! chunks together with the chosen token before them, so the mask schema without the
//! analysis costs one prefill (state window + the opening skeleton) and one chunk per FCU
//! after the first — 7 forward passes for a whole batch, each FCU's set being one set token
//! ([`super::tokenizer::ByteTokenizer`]). At a choice, logits outside the grammar's allowed
//! tokens are ignored and the best allowed token is taken (greedy). The constant prompt
//! prefix (BOS and the task header) is computed once ([`EnginePrefix`]) and copied into
//! every batch's cache. Rows whose chunks differ in length (the analysis text, finished
//! rows) are left-padded inside the chunk; padding takes no position and no attention.

use std::sync::Arc;

use hvacrl_schema::layout::ObsWindow;
use hvacrl_schema::{JointAction, Mask, MaskSourceKind};

use super::corpus::Task;
use super::engine::{Engine, EnginePrefix};
use super::grammar::{Constraint, GrammarOptions, Next, OutputSchema};
use super::model::{Llama, LlmError, Result};
use super::template::PromptFormat;
use super::tokenizer::Tokenizer;
use hvacrl_mask::parse::{parse_action_output, parse_mask_output};
use hvacrl_mask::source::{MaskSource, MaskSourceError};

/// Decoding settings.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodeOptions {
    /// Generate the analysis text, at most this many bytes (None: skip it, faster).
    pub analysis: Option<usize>,
    /// Steps of the window in the prompt (1..=5; the model's training setting).
    pub prompt_steps: usize,
    /// Largest batch run at once (bigger requests are split).
    pub max_batch: usize,
}

impl Default for DecodeOptions {
    fn default() -> Self {
        DecodeOptions {
            analysis: None,
            prompt_steps: 1,
            max_batch: 128,
        }
    }
}

/// One decoded answer.
#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    /// The JSON text (always valid under the schema).
    pub text: String,
    /// Tokens generated or forced after the prompt.
    pub output_tokens: usize,
}

/// One of the most likely next tokens.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TopToken {
    pub id: u32,
    /// Its text (empty for special tokens).
    pub text: String,
    pub logit: f32,
}

/// [`LlmModel::inspect`]'s answer.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Inspection {
    /// BOS, the task header, the window and the answer mark.
    pub prompt_ids: Vec<u32>,
    pub prompt_text: String,
    /// The most likely first tokens after the prompt, by logit (ties: lower id first).
    pub first_top: Vec<TopToken>,
    /// Greedy decoding without the grammar (what `generate(do_sample=False)` gives).
    pub greedy_ids: Vec<u32>,
    pub greedy_text: String,
    /// Whether the greedy run ended at EOS (else at the token limit).
    pub greedy_stopped_at_eos: bool,
    /// The answer under the output grammar (what masks are parsed from).
    pub constrained_text: String,
}

/// A language model ready to answer one task.
pub struct LlmModel {
    engine: Engine,
    tok: Arc<dyn Tokenizer>,
    format: PromptFormat,
    prefix: EnginePrefix,
    opts: DecodeOptions,
    version: u64,
}

impl LlmModel {
    /// Wrap a candle model (LoRA merged into the engine's weights) for `task`, with the
    /// embedded prompt template (`compact`) and the byte tokenizer.
    pub fn new(model: &Llama, task: Task, opts: DecodeOptions) -> Result<LlmModel> {
        if model.cfg.vocab_size != super::tokenizer::VOCAB_SIZE {
            return Err(LlmError::Invalid(format!(
                "the model has a vocabulary of {} tokens, the byte tokenizer has {}: a base \
                 with a real vocabulary decodes with its tokenizer.json (`--tokenizer`, or \
                 the tokenizer.json in the base directory)",
                model.cfg.vocab_size,
                super::tokenizer::VOCAB_SIZE
            )));
        }
        let format = PromptFormat::embedded(task, opts.prompt_steps);
        Self::with_format(model, format, opts)
    }

    /// Any tokenizer and template ([`PromptFormat`]), e.g. a real Llama with its
    /// tokenizer.json and the `paper` template. The compact template's window must be
    /// `opts.prompt_steps` steps.
    pub fn with_format(
        model: &Llama,
        format: PromptFormat,
        opts: DecodeOptions,
    ) -> Result<LlmModel> {
        let tok = format.tokenizer().clone();
        if tok.vocab_size() > model.cfg.vocab_size {
            return Err(LlmError::Invalid(format!(
                "the tokenizer has {} ids but the model only {} embedding rows",
                tok.vocab_size(),
                model.cfg.vocab_size
            )));
        }
        if !(1..=5).contains(&opts.prompt_steps) || opts.max_batch == 0 {
            return Err(LlmError::Invalid(format!(
                "decode options: prompt_steps {} (expected 1..=5), max_batch {} (> 0)",
                opts.prompt_steps, opts.max_batch
            )));
        }
        let t = format.template();
        if t.name == hvacrl_config::PromptTemplateName::Compact && t.steps != opts.prompt_steps {
            return Err(LlmError::Invalid(format!(
                "the compact template carries {} window steps but the decode options say {}",
                t.steps, opts.prompt_steps
            )));
        }
        let engine = Engine::from_model(model)?;
        let prefix = engine.prefix(&format.prefix_tokens())?;
        Ok(LlmModel {
            engine,
            tok,
            version: model_version(0, &opts) ^ format.fingerprint(),
            format,
            prefix,
            opts,
        })
    }

    /// Name the weights' version (a checksum of the weight files: caches filled by this
    /// model record it and refuse another model's). The decode options are mixed in, since
    /// they change the answers too.
    pub fn with_version(mut self, weights_checksum: u64) -> LlmModel {
        self.version = model_version(weights_checksum, &self.opts) ^ self.format.fingerprint();
        self
    }

    /// The task this model answers.
    pub fn task(&self) -> Task {
        self.format.task()
    }

    /// The prompt template and tokenizer.
    pub fn format(&self) -> &PromptFormat {
        &self.format
    }

    /// Settings.
    pub fn options(&self) -> &DecodeOptions {
        &self.opts
    }

    /// Tokens in the cached prefix.
    pub fn prefix_len(&self) -> usize {
        self.prefix.len()
    }

    fn grammar(&self) -> GrammarOptions {
        GrammarOptions {
            schema: match self.task() {
                Task::Mask => OutputSchema::Mask,
                Task::Direct => OutputSchema::Action,
            },
            max_analysis_bytes: self.opts.analysis,
        }
    }

    /// Decode answers for a batch of windows (split into `max_batch` pieces).
    pub fn generate(&self, windows: &[ObsWindow]) -> Result<Vec<Decoded>> {
        let mut out = Vec::with_capacity(windows.len());
        for chunk in windows.chunks(self.opts.max_batch) {
            out.extend(self.generate_batch(chunk)?);
        }
        Ok(out)
    }

    fn generate_batch(&self, windows: &[ObsWindow]) -> Result<Vec<Decoded>> {
        let b = windows.len();
        if b == 0 {
            return Ok(Vec::new());
        }
        let g = self.grammar();
        let tok = self.tok.as_ref();
        let prefer_sets = tok.set_token(1).is_some();
        let mut cons: Vec<Constraint> = (0..b).map(|_| Constraint::new(&g)).collect();
        let mut counts = vec![0usize; b];
        // first chunk: the window, then the forced opening of the answer
        let mut chunks: Vec<Vec<u32>> = Vec::with_capacity(b);
        for (r, w) in windows.iter().enumerate() {
            let mut c = self.query_tokens(w);
            self.push_forced(&mut cons[r], &mut c, &mut counts[r])?;
            chunks.push(c);
        }
        let first = chunks.iter().map(Vec::len).max().unwrap_or(1);
        let max_out = 16 + 24 * hvacrl_schema::N_ZONES + self.opts.analysis.unwrap_or(0) * 2;
        let cap = (self.prefix.len() + first + max_out).min(self.engine.max_positions());
        let mut cache = self.engine.new_cache(b, cap, Some(&self.prefix))?;
        let mut allowed = Vec::new();
        loop {
            let t = chunks.iter().map(Vec::len).max().unwrap_or(0);
            if t == 0 {
                break;
            }
            if cache.len() + t > cap {
                return Err(LlmError::Invalid(format!(
                    "decoding ran past {cap} positions (prompt too long for the model?)"
                )));
            }
            let mut tokens = Vec::with_capacity(b * t);
            let mut pads = Vec::with_capacity(b);
            for c in &chunks {
                pads.push(t - c.len());
                tokens.extend(std::iter::repeat_n(tok.pad(), t - c.len()));
                tokens.extend_from_slice(c);
            }
            let logits = self.engine.forward(&mut cache, &tokens, &pads)?;
            let v = self.engine.vocab_size();
            for r in 0..b {
                chunks[r].clear();
                if cons[r].is_done() {
                    continue;
                }
                cons[r].allowed_tokens(tok, prefer_sets, &mut allowed);
                let row = &logits[r * v..(r + 1) * v];
                let Some(&best) = allowed
                    .iter()
                    .filter(|&&id| (id as usize) < v)
                    .max_by(|&&a, &&b| row[a as usize].total_cmp(&row[b as usize]))
                else {
                    return Err(LlmError::Invalid(format!(
                        "no token of the vocabulary continues the output `{}`",
                        cons[r].output()
                    )));
                };
                let bytes = tok.token_bytes(best).unwrap_or_default();
                cons[r]
                    .push_bytes(bytes)
                    .map_err(|e| LlmError::Invalid(format!("grammar: {e}")))?;
                counts[r] += 1;
                let mut c = vec![best];
                self.push_forced(&mut cons[r], &mut c, &mut counts[r])?;
                if cons[r].is_done() {
                    // nothing after the end needs the model
                    c.clear();
                }
                chunks[r] = c;
            }
        }
        Ok(cons
            .into_iter()
            .zip(counts)
            .map(|(c, n)| Decoded {
                text: c.output().to_string(),
                output_tokens: n,
            })
            .collect())
    }

    /// The per-query part of the prompt: the template's query for the window.
    fn query_tokens(&self, window: &ObsWindow) -> Vec<u32> {
        self.format.query_tokens(window)
    }

    /// What the model says for one window, for cross-checks from outside (`hvacrl llm
    /// generate`): the prompt's ids and text, the `top` most likely first tokens after the
    /// prompt (unconstrained), the greedy continuation without the grammar up to EOS or
    /// `max_tokens`, and the constrained answer hvacrl decodes.
    pub fn inspect(&self, window: &ObsWindow, top: usize, max_tokens: usize) -> Result<Inspection> {
        let tok = self.tok.as_ref();
        let query = self.query_tokens(window);
        let mut prompt_ids = self.prefix.tokens.clone();
        prompt_ids.extend_from_slice(&query);
        let cap = (prompt_ids.len() + max_tokens).min(self.engine.max_positions());
        if prompt_ids.len() >= cap {
            return Err(LlmError::Invalid(format!(
                "the prompt's {} tokens leave no room within the model's {} positions",
                prompt_ids.len(),
                self.engine.max_positions()
            )));
        }
        let mut cache = self.engine.new_cache(1, cap, Some(&self.prefix))?;
        let mut logits = self.engine.forward(&mut cache, &query, &[0])?;
        let mut order: Vec<u32> = (0..logits.len() as u32).collect();
        order.sort_by(|&a, &b| {
            logits[b as usize]
                .total_cmp(&logits[a as usize])
                .then(a.cmp(&b))
        });
        let first_top = order
            .iter()
            .take(top)
            .map(|&id| TopToken {
                id,
                text: tok.decode(&[id]),
                logit: logits[id as usize],
            })
            .collect();
        let mut greedy = Vec::new();
        let mut stopped_at_eos = false;
        // The prompt leaves room (checked above): at least one token is generated.
        loop {
            let best = (0..logits.len() as u32)
                .max_by(|&a, &b| {
                    logits[a as usize]
                        .total_cmp(&logits[b as usize])
                        .then(b.cmp(&a))
                })
                .unwrap_or(0);
            if best == self.format.stop() || Some(best) == tok.eos() {
                stopped_at_eos = true;
                break;
            }
            greedy.push(best);
            if prompt_ids.len() + greedy.len() >= cap {
                break;
            }
            logits = self.engine.forward(&mut cache, &[best], &[0])?;
        }
        let constrained = self.generate(std::slice::from_ref(window))?;
        Ok(Inspection {
            prompt_text: tok.decode(&prompt_ids),
            prompt_ids,
            first_top,
            greedy_text: tok.decode(&greedy),
            greedy_ids: greedy,
            greedy_stopped_at_eos: stopped_at_eos,
            constrained_text: constrained
                .into_iter()
                .next()
                .map(|d| d.text)
                .unwrap_or_default(),
        })
    }

    /// Append the grammar's forced run (if any) to `chunk`.
    fn push_forced(
        &self,
        c: &mut Constraint,
        chunk: &mut Vec<u32>,
        count: &mut usize,
    ) -> Result<()> {
        if let Next::Forced(s) = c.next() {
            let s = s.to_string();
            let ids = self.tok.encode(&s);
            c.push_bytes(s.as_bytes())
                .map_err(|e| LlmError::Invalid(format!("grammar: {e}")))?;
            *count += ids.len();
            chunk.extend(ids);
        }
        Ok(())
    }

    /// Generate for a batch and read every output with `read`; `refusal` when this model
    /// does not answer `task`.
    fn generate_read<T>(
        &self,
        windows: &[ObsWindow],
        task: Task,
        refusal: &str,
        read: impl Fn(&str) -> Result<T>,
    ) -> Result<Vec<T>> {
        if self.task() != task {
            return Err(LlmError::Invalid(refusal.into()));
        }
        self.generate(windows)?
            .into_iter()
            .map(|d| read(&d.text))
            .collect()
    }

    /// Masks for a batch (mask task).
    pub fn masks(&self, windows: &[ObsWindow]) -> Result<Vec<Mask>> {
        self.generate_read(
            windows,
            Task::Mask,
            "this model answers the direct task, not masks",
            |text| {
                parse_mask_output(text)
                    .map(|p| p.mask)
                    .map_err(|e| bad_output(text, e))
            },
        )
    }

    /// Joint actions for a batch (direct task).
    pub fn actions(&self, windows: &[ObsWindow]) -> Result<Vec<JointAction>> {
        self.generate_read(
            windows,
            Task::Direct,
            "this model answers masks, not actions",
            |text| {
                parse_action_output(text)
                    .map_err(|e| bad_output(text, e))
                    .and_then(|p| {
                        JointAction::from_levels(p.levels)
                            .map_err(|e| LlmError::Invalid(e.to_string()))
                    })
            },
        )
    }
}

/// The version a model reports: its weights' checksum with the decode options mixed in.
pub fn model_version(weights_checksum: u64, opts: &DecodeOptions) -> u64 {
    weights_checksum
        ^ ((opts.prompt_steps as u64) << 56 | opts.analysis.map_or(0, |a| a as u64 + 1))
}

impl MaskSource for LlmModel {
    fn kind(&self) -> MaskSourceKind {
        MaskSourceKind::Llm
    }

    fn model_version(&self) -> u64 {
        self.version
    }

    fn batches(&self) -> bool {
        true
    }

    fn mask(&self, obs: &ObsWindow) -> std::result::Result<Mask, MaskSourceError> {
        self.masks(std::slice::from_ref(obs))
            .map_err(|e| MaskSourceError::Failed {
                source_name: "llm",
                message: e.to_string(),
            })
            .and_then(|v| {
                v.into_iter().next().ok_or(MaskSourceError::Failed {
                    source_name: "llm",
                    message: "no output".into(),
                })
            })
    }

    fn masks(&self, batch: &[ObsWindow]) -> Vec<std::result::Result<Mask, MaskSourceError>> {
        match LlmModel::masks(self, batch) {
            Ok(v) => v.into_iter().map(Ok).collect(),
            Err(e) => batch
                .iter()
                .map(|_| {
                    Err(MaskSourceError::Failed {
                        source_name: "llm",
                        message: e.to_string(),
                    })
                })
                .collect(),
        }
    }
}

/// An output that does not parse.
fn bad_output(text: &str, e: impl std::fmt::Display) -> LlmError {
    LlmError::Invalid(format!("output `{text}`: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::LlamaConfig;
    use crate::tokenizer::VOCAB_SIZE;
    use hvacrl_schema::layout::OBS_DIM;
    use hvacrl_schema::Rng;

    fn windows(n: usize, seed: u64) -> Vec<ObsWindow> {
        let mut rng = Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let mut w = [0f32; OBS_DIM];
                for v in w.iter_mut() {
                    *v = (rng.uniform() * 30.0) as f32;
                }
                w
            })
            .collect()
    }

    fn model() -> Llama {
        let mut c = LlamaConfig::embedded(VOCAB_SIZE);
        c.hidden_size = 32;
        c.intermediate_size = 48;
        c.num_hidden_layers = 2;
        Llama::init(c, 9).unwrap().0
    }

    #[test]
    fn untrained_model_still_gives_valid_masks_and_actions_batched_or_not() {
        let m = model();
        let ws = windows(5, 1);
        for analysis in [None, Some(40)] {
            let opts = DecodeOptions {
                analysis,
                prompt_steps: 2,
                max_batch: 3,
            };
            let lm = LlmModel::new(&m, Task::Mask, opts.clone()).unwrap();
            let batched = lm.generate(&ws).unwrap();
            for (w, d) in ws.iter().zip(&batched) {
                assert!(parse_mask_output(&d.text).is_ok(), "{}", d.text);
                // the same answer alone as in a batch (left padding is exact)
                let alone = lm.generate(std::slice::from_ref(w)).unwrap();
                assert_eq!(alone[0].text, d.text);
                assert_eq!(d.text.contains("analysis"), analysis.is_some());
            }
            let lm = LlmModel::new(&m, Task::Direct, opts).unwrap();
            let acts = lm.actions(&ws).unwrap();
            assert_eq!(acts.len(), 5);
        }
    }
}

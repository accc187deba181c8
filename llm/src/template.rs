//! Prompt templates: how a state becomes the model's prompt and a label its answer. One
//! template serves `hvacrl labels build`'s export, the training text of `llm pretrain` and
//! `llm finetune`, and decoding, so a model is prompted at run time as it was trained.
//!
//! - **`compact`** (the embedded model's): BOS, a one-line task header, the newest
//!   `[llm] prompt_steps` steps of the window, `=>`; the answer follows, then EOS. A
//!   byte-level model this small cannot use the paper's prose, and training on it would
//!   cost 3× the tokens per example.
//! - **`paper`**: the paper's instruction, domain knowledge and output schema
//!   ([`hvacrl_mask::prompt::instruction`]), the 5-step window, in Llama 3's chat format exactly
//!   as LLaMA-Factory's `llama3` template applies it to the Alpaca rows `labels build`
//!   writes (`instruction + "\n" + input` as the user turn):
//!
//!   ```text
//!   <bos><|start_header_id|>user<|end_header_id|>\n\n{instruction}\n{input}<|eot_id|>
//!   <|start_header_id|>assistant<|end_header_id|>\n\n   … answer …   <|eot_id|>
//!   ```
//!
//!   The tokenizer must have the three chat tokens as single tokens (a Llama 3
//!   `tokenizer.json` has them); a vocabulary without them is refused by name.
//!
//! The prompt splits into a constant prefix, whose keys and values a decoder computes once
//! ([`PromptFormat::prefix_tokens`]), and the per-state query
//! ([`PromptFormat::query_tokens`]); the split falls where the text between two special
//! tokens breaks at a newline before the window, so a byte-level BPE (Llama 3's
//! pre-tokenizer splits there) encodes the two halves as it encodes the whole.

use std::sync::Arc;

use hvacrl_config::PromptTemplateName;
use hvacrl_schema::layout::{ObsWindow, WINDOW};
use hvacrl_schema::{JointAction, Mask, Rng};

use super::corpus::{Example, Labelled, Task, ANSWER_MARK};
use super::model::{LlmError, Result};
use super::tokenizer::{ByteTokenizer, Tokenizer};
use hvacrl_mask::parse::{render_action_output, render_mask_output};
use hvacrl_mask::prompt::{analysis, direct_instruction, instruction, serialize_recent};

/// Llama 3's chat tokens, in the order the paper template needs them.
pub const CHAT_TOKENS: [&str; 3] = ["<|start_header_id|>", "<|end_header_id|>", "<|eot_id|>"];

/// A template for one task at the text level: what `labels build` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Template {
    pub name: PromptTemplateName,
    pub task: Task,
    /// Steps of the window in the prompt (`paper`: always 5).
    pub steps: usize,
}

impl Template {
    /// `name` for `task`; `prompt_steps` (1..=5) is the compact template's window.
    pub fn new(name: PromptTemplateName, task: Task, prompt_steps: usize) -> Template {
        let steps = match name {
            PromptTemplateName::Compact => prompt_steps.clamp(1, WINDOW),
            PromptTemplateName::Paper => WINDOW,
        };
        Template { name, task, steps }
    }

    /// The Alpaca row's `instruction`: the constant part of the user turn.
    pub fn instruction(&self) -> String {
        match (self.name, self.task) {
            (PromptTemplateName::Compact, t) => t.header().trim_end_matches('\n').to_string(),
            (PromptTemplateName::Paper, Task::Mask) => instruction(),
            (PromptTemplateName::Paper, Task::Direct) => direct_instruction(),
        }
    }

    /// The Alpaca row's `input`: the state.
    pub fn input(&self, obs: &ObsWindow) -> String {
        let window = serialize_recent(obs, self.steps);
        match self.name {
            PromptTemplateName::Compact => window + ANSWER_MARK,
            PromptTemplateName::Paper => window,
        }
    }

    /// The LLaMA-Factory template that turns this template's Alpaca rows into its prompts
    /// (`paper`: `llama3`); None for `compact`, which no LLaMA-Factory template reproduces
    /// (it has BOS and EOS but no chat markup).
    pub fn llamafactory_template(&self) -> Option<&'static str> {
        match self.name {
            PromptTemplateName::Compact => None,
            PromptTemplateName::Paper => Some("llama3"),
        }
    }

    /// The answer text for a label: the mask sets (mask task) or the levels (direct),
    /// with the rule-based analysis when `with_analysis`.
    pub fn answer(
        &self,
        obs: &ObsWindow,
        mask: Mask,
        action: JointAction,
        with_analysis: bool,
    ) -> String {
        let text = with_analysis.then(|| analysis(obs, mask));
        match self.task {
            Task::Mask => render_mask_output(mask, text.as_deref()),
            Task::Direct => render_action_output(action, text.as_deref()),
        }
    }
}

/// A template with a tokenizer: token ids for prompts and answers.
#[derive(Clone)]
pub struct PromptFormat {
    template: Template,
    tok: Arc<dyn Tokenizer>,
    bos: Option<u32>,
    stop: u32,
    /// `paper`: the ids of [`CHAT_TOKENS`].
    chat: Option<[u32; 3]>,
}

impl std::fmt::Debug for PromptFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PromptFormat")
            .field("template", &self.template)
            .field("vocab_size", &self.tok.vocab_size())
            .field("bos", &self.bos)
            .field("stop", &self.stop)
            .finish()
    }
}

impl PromptFormat {
    /// `template` with `tok`. Refused: a `paper` template whose tokenizer lacks one of the
    /// chat tokens, a `compact` one whose tokenizer has no end-of-sequence token.
    pub fn new(template: Template, tok: Arc<dyn Tokenizer>) -> Result<PromptFormat> {
        let (stop, chat) = match template.name {
            PromptTemplateName::Compact => {
                let eos = tok.eos().ok_or_else(|| {
                    LlmError::Invalid(
                        "template compact ends every answer with the end-of-sequence token, \
                         and the tokenizer has none (name it as `eos_token` in the \
                         tokenizer_config.json beside tokenizer.json)"
                            .into(),
                    )
                })?;
                (eos, None)
            }
            PromptTemplateName::Paper => {
                let ids: Vec<Option<u32>> = CHAT_TOKENS.iter().map(|t| tok.token_id(t)).collect();
                let missing: Vec<&str> = CHAT_TOKENS
                    .iter()
                    .zip(&ids)
                    .filter(|(_, id)| id.is_none())
                    .map(|(t, _)| *t)
                    .collect();
                if !missing.is_empty() {
                    return Err(LlmError::Invalid(format!(
                        "template paper is Llama 3's chat format and needs the tokens {} as \
                         single tokens; this tokenizer has no {}: use a Llama 3 \
                         tokenizer.json, or template compact",
                        CHAT_TOKENS.join(", "),
                        missing.join(", ")
                    )));
                }
                let [a, b, c] = [ids[0], ids[1], ids[2]].map(|id| id.unwrap_or_default());
                (c, Some([a, b, c]))
            }
        };
        Ok(PromptFormat {
            template,
            bos: tok.bos(),
            tok,
            stop,
            chat,
        })
    }

    /// The embedded model's format for `task`: `compact` with the byte tokenizer.
    pub fn embedded(task: Task, prompt_steps: usize) -> PromptFormat {
        PromptFormat {
            template: Template::new(PromptTemplateName::Compact, task, prompt_steps),
            tok: Arc::new(ByteTokenizer),
            bos: ByteTokenizer.bos(),
            stop: ByteTokenizer.eos().unwrap_or(super::tokenizer::EOS_ID),
            chat: None,
        }
    }

    /// The text-level template.
    pub fn template(&self) -> Template {
        self.template
    }

    /// The task it prompts for.
    pub fn task(&self) -> Task {
        self.template.task
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &Arc<dyn Tokenizer> {
        &self.tok
    }

    /// The token that ends an answer (`compact`: EOS; `paper`: `<|eot_id|>`).
    pub fn stop(&self) -> u32 {
        self.stop
    }

    /// The constant prompt prefix.
    pub fn prefix_tokens(&self) -> Vec<u32> {
        let mut v: Vec<u32> = self.bos.into_iter().collect();
        match self.chat {
            None => v.extend(self.tok.encode(self.template.task.header())),
            Some([sh, eh, _]) => {
                v.push(sh);
                v.extend(self.tok.encode("user"));
                v.push(eh);
                v.extend(
                    self.tok
                        .encode(&format!("\n\n{}\n", self.template.instruction())),
                );
            }
        }
        v
    }

    /// The per-state part of the prompt, up to where the answer starts.
    pub fn query_tokens(&self, obs: &ObsWindow) -> Vec<u32> {
        let mut v = self.tok.encode(&self.template.input(obs));
        if let Some([sh, eh, eot]) = self.chat {
            v.extend([eot, sh]);
            v.extend(self.tok.encode("assistant"));
            v.push(eh);
            v.extend(self.tok.encode("\n\n"));
        }
        v
    }

    /// An answer's ids: its text (level sets as set tokens where the vocabulary has them)
    /// and the stop token.
    pub fn answer_tokens(&self, text: &str) -> Vec<u32> {
        let mut v = self.tok.encode_answer(text);
        v.push(self.stop);
        v
    }

    /// One training example.
    pub fn example(
        &self,
        obs: &ObsWindow,
        mask: Mask,
        action: JointAction,
        with_analysis: bool,
    ) -> Example {
        let mut prompt = self.prefix_tokens();
        prompt.extend(self.query_tokens(obs));
        let target = self.answer_tokens(&self.template.answer(obs, mask, action, with_analysis));
        Example {
            task: self.template.task,
            prompt,
            target,
        }
    }

    /// What a decoder's answers depend on besides the weights: 0 for the embedded format
    /// (`compact` over the byte vocabulary, however it was loaded), so its caches' versions
    /// are those of earlier releases; a digest of the template and the tokenizer otherwise.
    pub fn fingerprint(&self) -> u64 {
        let tok = self.tok.fingerprint();
        if self.template.name == PromptTemplateName::Compact && tok == ByteTokenizer.fingerprint() {
            return 0;
        }
        let mut buf = Vec::with_capacity(64);
        buf.extend_from_slice(self.template.name.name().as_bytes());
        buf.extend_from_slice(self.template.task.name().as_bytes());
        buf.extend_from_slice(&(self.template.steps as u64).to_le_bytes());
        buf.extend_from_slice(&tok.to_le_bytes());
        hvacrl_schema::checksum64(&buf)
    }
}

/// Examples for each format's task from labelled states; a share `analysis_share` of them
/// carry the rule-based analysis text.
pub fn examples(
    states: &[Labelled],
    formats: &[&PromptFormat],
    analysis_share: f64,
    seed: u64,
) -> Vec<Example> {
    let mut rng = Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(states.len() * formats.len());
    for s in states {
        for f in formats {
            let with = rng.uniform() < analysis_share;
            out.push(f.example(&s.obs, s.mask, s.action, with));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokenizer::{BOS_ID, EOS_ID};
    use hvacrl_mask::parse::{parse_action_output, parse_mask_output};
    use hvacrl_schema::layout;

    fn window() -> ObsWindow {
        let mut w = [0f32; layout::OBS_DIM];
        for k in 0..WINDOW {
            let s = &mut w[k * layout::STEP_DIM..(k + 1) * layout::STEP_DIM];
            for z in 0..7 {
                s[layout::ZONE_TEMP.offset + z] = 25.0 + z as f32 * 0.2 + k as f32 * 0.1;
                s[layout::OCCUPANCY.offset + z] = (z % 2) as f32;
            }
            s[layout::OUTDOOR_TEMP.offset] = 30.0 + k as f32;
            s[layout::TIME.offset + 1] = 1.0;
        }
        w
    }

    #[test]
    fn compact_is_the_embedded_prompt_and_answer() {
        let f = PromptFormat::embedded(Task::Mask, 1);
        let obs = window();
        let mut want = vec![BOS_ID];
        want.extend(ByteTokenizer.encode(Task::Mask.header()));
        assert_eq!(f.prefix_tokens(), want);
        let q = f.query_tokens(&obs);
        assert_eq!(
            ByteTokenizer.decode(&q),
            serialize_recent(&obs, 1) + ANSWER_MARK
        );
        let mask = Mask::from_zone_sets([1, 3, 15, 2, 6, 8, 9]).unwrap();
        let action = JointAction::from_levels([0, 1, 3, 1, 2, 3, 0]).unwrap();
        let e = f.example(&obs, mask, action, false);
        assert_eq!(*e.target.last().unwrap(), EOS_ID);
        assert_eq!(
            e.target.iter().filter(|&&t| t > 258 && t < 274).count(),
            7,
            "one set token per FCU"
        );
        assert_eq!(
            parse_mask_output(&ByteTokenizer.decode(&e.target))
                .unwrap()
                .mask,
            mask
        );
        let d = PromptFormat::embedded(Task::Direct, 1).example(&obs, mask, action, true);
        assert_eq!(
            parse_action_output(&ByteTokenizer.decode(&d.target))
                .unwrap()
                .levels,
            action.levels()
        );
        // LLaMA-Factory's Alpaca converter joins instruction and input with a newline:
        // that is the prompt after BOS.
        let t = f.template();
        assert_eq!(
            ByteTokenizer.decode(&[f.prefix_tokens(), q].concat()),
            format!("{}\n{}", t.instruction(), t.input(&obs))
        );
        assert_eq!(t.llamafactory_template(), None);
        assert_eq!(f.fingerprint(), 0);
    }

    #[test]
    fn paper_needs_the_chat_tokens_and_keeps_five_steps() {
        let t = Template::new(PromptTemplateName::Paper, Task::Mask, 1);
        assert_eq!(t.steps, 5);
        assert_eq!(t.input(&window()).lines().count(), 5);
        assert!(t.instruction().contains("Domain knowledge"));
        assert!(Template::new(PromptTemplateName::Paper, Task::Direct, 1)
            .instruction()
            .contains("\"actions\""));
        assert_eq!(t.llamafactory_template(), Some("llama3"));
        let e = PromptFormat::new(t, Arc::new(ByteTokenizer)).unwrap_err();
        let msg = e.to_string();
        for name in CHAT_TOKENS {
            assert!(msg.contains(name), "{msg}");
        }
        assert!(msg.contains("template compact"), "{msg}");
    }
}

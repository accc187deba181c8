//! `hvacrl llm …`: pretrain the small base model, LoRA fine-tune it (mask sets or direct
//! control), evaluate it against the kNN labels on the held-out days.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand, ValueEnum};
use hvacrl_config::Config;
use hvacrl_llm::corpus::{simulated_states, with_logged, Example, Task};
use hvacrl_llm::eval::{direct_quality, mask_quality};
use hvacrl_llm::factory::{resolve_tokenizer, write_adapter_format, BuiltLm, LlmData};
use hvacrl_llm::lora::{self, LoraConfig};
use hvacrl_llm::model::{Llama, LlamaConfig};
use hvacrl_llm::template::examples;
use hvacrl_llm::template::{PromptFormat, Template};
use hvacrl_llm::tokenizer::{ByteTokenizer, HfTokenizer, Tokenizer};
use hvacrl_llm::train::{train, CurvePoint, LossOn, TrainOptions};
use hvacrl_report::figures::loss_curves;
use hvacrl_schema::Rng;
use serde::Serialize;

use crate::args::{LabelFrom, LmArgs, TemplateArg};
use crate::context::Context;
use crate::display::bar;

/// The record split the language model trains and is evaluated on.
fn llm_data(ctx: &Context) -> Result<LlmData> {
    let cfg = ctx.config()?;
    let record = ctx.record(&cfg)?;
    Ok(LlmData::new(cfg, &record)?)
}

/// Which output the model is trained for.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum TaskArg {
    /// Feasible level sets per FCU (the hierarchical method's masks).
    Mask,
    /// One level per FCU (the direct-LLM control baseline).
    Direct,
}

impl From<TaskArg> for Task {
    fn from(t: TaskArg) -> Task {
        match t {
            TaskArg::Mask => Task::Mask,
            TaskArg::Direct => Task::Direct,
        }
    }
}

#[derive(Subcommand, Debug)]
pub enum LlmCmd {
    /// Pretrain the small Llama-architecture base model on CPU on text the project
    /// generates: prompts and answers (both tasks) from the record's training days and
    /// from simulated days, language-model loss on every token.
    Pretrain {
        /// Output directory (Hugging Face layout: config.json, model.safetensors).
        #[arg(long, default_value = "runs/llm/base")]
        out: PathBuf,
        /// Epochs (default: [llm] pretrain_epochs).
        #[arg(long)]
        epochs: Option<u32>,
        /// Simulated days added to the record's (default: [llm] pretrain_sim_days).
        #[arg(long)]
        sim_days: Option<u32>,
        /// Train on at most this many examples (a random subset; for smoke runs).
        #[arg(long)]
        limit: Option<usize>,
        /// A Hugging Face tokenizer.json: the base gets its vocabulary (default: `[llm]
        /// tokenizer`, else the embedded byte vocabulary); it is copied into the output.
        #[arg(long)]
        tokenizer: Option<PathBuf>,
        /// Prompt template of the training text (default: `[llm] template`).
        #[arg(long, value_enum)]
        template: Option<TemplateArg>,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// LoRA supervised fine-tuning of a base model with the paper's recipe (cosine
    /// schedule, warm-up, epochs, effective batch and learning rate from [llm]; loss on the
    /// answer tokens only); writes a PEFT adapter.
    Finetune {
        /// Base model directory.
        #[arg(long, default_value = "runs/llm/base")]
        base: PathBuf,
        /// What to train for.
        #[arg(long, value_enum, default_value = "mask")]
        task: TaskArg,
        /// Adapter output directory (default: runs/llm/<task>-lora).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Epochs (default: [llm] epochs).
        #[arg(long)]
        epochs: Option<u32>,
        /// Train on at most this many examples (a random subset; for smoke runs).
        #[arg(long)]
        limit: Option<usize>,
        /// A Hugging Face tokenizer.json (default: `[llm] tokenizer`, else the base
        /// directory's tokenizer.json, else the embedded byte vocabulary).
        #[arg(long)]
        tokenizer: Option<PathBuf>,
        /// Prompt template (default: `[llm] template`); recorded beside the adapter, and
        /// decoding it with another is refused.
        #[arg(long, value_enum)]
        template: Option<TemplateArg>,
        /// The mask task's targets: the record's states with their kNN sets, or the
        /// planner's labelled states with the `planner` source's sets (`[planner_labels]`).
        #[arg(long, value_enum, default_value_t = LabelFrom::Knn)]
        labels: LabelFrom,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Quality on the held-out days against the kNN labels: per-FCU exact-set match,
    /// precision and recall of allowed levels, the share of steps whose logged action lies
    /// inside the model's mask, the valid-output rate, the remaining action share.
    Eval {
        #[command(flatten)]
        model: ModelArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// What the model says for one recorded state, for cross-checks from outside (e.g.
    /// against transformers' `generate()`): the prompt's ids and text, the most likely
    /// first tokens with their logits, the greedy continuation without the grammar and the
    /// constrained answer hvacrl decodes.
    Generate {
        /// The state's day (YYYY-MM-DD, any day of the record).
        #[arg(long)]
        day: String,
        /// The state's control step of that day (0 = 09:00).
        #[arg(long)]
        step: u32,
        #[command(flatten)]
        model: ModelArgs,
        /// First tokens listed, by logit.
        #[arg(long, default_value_t = 10)]
        top: usize,
        /// Most tokens of the unconstrained greedy continuation.
        #[arg(long, default_value_t = 400)]
        max_tokens: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Which model answers: the task and the model.
#[derive(Args, Debug)]
pub struct ModelArgs {
    /// Which model: the mask sets or the direct-control answers.
    #[arg(long, value_enum, default_value = "mask")]
    task: TaskArg,
    #[command(flatten)]
    lm: LmArgs,
}

impl ModelArgs {
    /// The task and its model ready to decode.
    fn build(&self, cfg: &Config) -> Result<(Task, BuiltLm)> {
        let task: Task = self.task.into();
        Ok((task, self.lm.choice().build(cfg, task)?))
    }
}

/// What a training command reports.
#[derive(Serialize)]
struct TrainSummary {
    what: String,
    out: String,
    parameters: usize,
    trainable_parameters: usize,
    train_examples: usize,
    val_examples: usize,
    val_days: Vec<String>,
    steps: usize,
    epochs: u32,
    seconds: f64,
    tokens_per_s: f64,
    first_train_loss: f64,
    final_train_loss: f64,
    /// Mean of the last epoch's step losses.
    last_epoch_train_loss: f64,
    final_val_loss: Option<f64>,
    val_losses: Vec<f64>,
}

fn write_curve(dir: &Path, title: &str, curve: &[CurvePoint]) -> Result<()> {
    let mut csv = String::from("step,epoch,learning_rate,train_loss,val_loss,tokens_per_s\n");
    for p in curve {
        csv.push_str(&format!(
            "{},{:.4},{:.6e},{:.5},{},{:.0}\n",
            p.step,
            p.epoch,
            p.learning_rate,
            p.train_loss,
            p.val_loss.map(|v| format!("{v:.5}")).unwrap_or_default(),
            p.tokens_per_s
        ));
    }
    std::fs::write(dir.join("curve.csv"), csv)
        .with_context(|| format!("writing {}", dir.join("curve.csv").display()))?;
    let tr: Vec<(f64, f64)> = curve
        .iter()
        .map(|p| (p.step as f64, p.train_loss))
        .collect();
    let va: Vec<(f64, f64)> = curve
        .iter()
        .filter_map(|p| p.val_loss.map(|v| (p.step as f64, v)))
        .collect();
    loss_curves(&dir.join("loss.png"), title, &tr, &va)?;
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn summarize(
    what: &str,
    out: &Path,
    parameters: usize,
    trainable: usize,
    n_train: usize,
    n_val: usize,
    data: &LlmData,
    epochs: u32,
    curve: &[CurvePoint],
    seconds: f64,
) -> TrainSummary {
    let per_epoch = curve.len() / epochs.max(1) as usize;
    let last: Vec<f64> = curve[curve.len().saturating_sub(per_epoch.max(1))..]
        .iter()
        .map(|p| p.train_loss)
        .collect();
    let val_losses: Vec<f64> = curve.iter().filter_map(|p| p.val_loss).collect();
    TrainSummary {
        what: what.to_string(),
        out: out.display().to_string(),
        parameters,
        trainable_parameters: trainable,
        train_examples: n_train,
        val_examples: n_val,
        val_days: data.val_days.clone(),
        steps: curve.len(),
        epochs,
        seconds,
        tokens_per_s: curve.iter().map(|p| p.tokens_per_s).sum::<f64>() / curve.len().max(1) as f64,
        first_train_loss: curve.first().map_or(f64::NAN, |p| p.train_loss),
        final_train_loss: curve.last().map_or(f64::NAN, |p| p.train_loss),
        last_epoch_train_loss: last.iter().sum::<f64>() / last.len().max(1) as f64,
        final_val_loss: val_losses.last().copied(),
        val_losses,
    }
}

/// Write `train.json` next to the weights and print the summary.
fn print_summary(out: &Path, s: &TrainSummary, json: bool) -> Result<()> {
    let path = out.join("train.json");
    std::fs::write(&path, serde_json::to_string_pretty(s)?)
        .with_context(|| format!("writing {}", path.display()))?;
    if json {
        println!("{}", serde_json::to_string_pretty(s)?);
        return Ok(());
    }
    println!(
        "{}: {} steps ({} epochs) over {} examples in {:.0} s ({:.0} tokens/s); {} trainable of {} parameters",
        s.what,
        s.steps,
        s.epochs,
        s.train_examples,
        s.seconds,
        s.tokens_per_s,
        s.trainable_parameters,
        s.parameters
    );
    println!(
        "training loss {:.4} -> {:.4} (last epoch mean {:.4}); validation loss per epoch: {}",
        s.first_train_loss,
        s.final_train_loss,
        s.last_epoch_train_loss,
        s.val_losses
            .iter()
            .map(|v| format!("{v:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!("written to {} (curve.csv, loss.png)", s.out);
    Ok(())
}

/// At most `limit` training examples (a seeded random subset) and a proportional share
/// of the validation examples.
fn limited(
    mut train: Vec<Example>,
    mut val: Vec<Example>,
    limit: Option<usize>,
    seed: u64,
) -> (Vec<Example>, Vec<Example>) {
    let Some(n) = limit else {
        return (train, val);
    };
    let mut rng = Rng::seed_from_u64(seed ^ 0x6c696d);
    for v in [&mut train, &mut val] {
        for i in (1..v.len()).rev() {
            let j = rng.below(i as u64 + 1) as usize;
            v.swap(i, j);
        }
    }
    let keep_val = if train.is_empty() {
        0
    } else {
        (val.len() * n).div_ceil(train.len()).min(val.len())
    };
    train.truncate(n.max(1));
    val.truncate(keep_val);
    (train, val)
}

/// Refuse examples longer than the model's positions, naming the longest.
fn check_fits(examples: &[Example], max_positions: usize) -> Result<()> {
    if let Some(e) = examples
        .iter()
        .max_by_key(|e| e.prompt.len() + e.target.len())
    {
        let n = e.prompt.len() + e.target.len();
        if n > max_positions {
            bail!(
                "the longest training example has {n} tokens ({} prompt, {} answer) but the \
                 model has {max_positions} positions: use a shorter template (compact, or fewer \
                 [llm] prompt_steps) or a base with more positions ([llm] max_positions for \
                 llm pretrain)",
                e.prompt.len(),
                e.target.len()
            );
        }
    }
    Ok(())
}

/// The `[llm]` recipe shared by pretraining and fine-tuning (batch, warm-up, seed; no
/// weight decay, gradient-norm clip 1.0).
fn train_options(cfg: &Config, epochs: u32, learning_rate: f64, loss_on: LossOn) -> TrainOptions {
    let m = &cfg.llm;
    TrainOptions {
        epochs: epochs as usize,
        batch: m.effective_batch as usize,
        learning_rate,
        warmup_steps: m.warmup_steps as usize,
        weight_decay: 0.0,
        max_grad_norm: 1.0,
        loss_on,
        seed: m.seed,
    }
}

/// The base model of `[llm]`'s shape over `tok`'s vocabulary.
fn base_config(cfg: &Config, tok: &dyn Tokenizer) -> LlamaConfig {
    let m = &cfg.llm;
    let mut c = LlamaConfig::embedded(tok.vocab_size());
    c.hidden_size = m.hidden_size as usize;
    c.num_hidden_layers = m.num_layers as usize;
    c.num_attention_heads = m.num_heads as usize;
    c.num_key_value_heads = Some(m.num_kv_heads as usize);
    c.intermediate_size = m.intermediate_size as usize;
    c.max_position_embeddings = m.max_positions as usize;
    c.bos_token_id = tok.bos().map(Into::into);
    c.eos_token_id = tok.eos().map(Into::into);
    c.pad_token_id = Some(tok.pad().into());
    c
}

/// Copy a tokenizer.json (and the tokenizer_config.json beside it, if any) into `out`.
fn copy_tokenizer_files(src: &Path, out: &Path) -> Result<()> {
    std::fs::copy(src, out.join("tokenizer.json"))
        .with_context(|| format!("copying {} into {}", src.display(), out.display()))?;
    let cfg = src.with_file_name("tokenizer_config.json");
    if cfg.is_file() {
        std::fs::copy(&cfg, out.join("tokenizer_config.json"))
            .with_context(|| format!("copying {} into {}", cfg.display(), out.display()))?;
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run_training(
    model: &Llama,
    vars: &hvacrl_llm::model::NamedVars,
    train_ex: &[Example],
    val_ex: &[Example],
    opts: &TrainOptions,
    quiet: bool,
    label: &str,
    save: &mut dyn FnMut() -> hvacrl_llm::model::Result<()>,
) -> Result<Vec<CurvePoint>> {
    let steps = train_ex.len().div_ceil(opts.batch) * opts.epochs;
    let pb = bar(quiet, steps as u64, label);
    let mut log_every = (steps / 10).max(1);
    if !quiet {
        log_every = usize::MAX;
    }
    let curve = train(
        model,
        vars,
        train_ex,
        val_ex,
        opts,
        &mut |p| {
            pb.inc(1);
            pb.set_message(format!("loss {:.4}", p.train_loss));
            if let Some(v) = p.val_loss {
                pb.println(format!("epoch {:.0}: validation loss {v:.4}", p.epoch));
            }
            if p.step % log_every == 0 {
                eprintln!("{label}: step {}/{steps}, loss {:.4}", p.step, p.train_loss);
            }
        },
        &mut |_, _| save(),
    )?;
    pb.finish_and_clear();
    Ok(curve)
}

pub fn run(ctx: &Context, cmd: LlmCmd) -> Result<()> {
    match cmd {
        LlmCmd::Pretrain {
            out,
            epochs,
            sim_days,
            limit,
            tokenizer,
            template,
            json,
            quiet,
        } => {
            let started = Instant::now();
            let data = llm_data(ctx)?;
            let m = &data.cfg.llm;
            let steps = m.prompt_steps as usize;
            let sim = simulated_states(
                &data.cfg,
                data.library.clone(),
                &data.index,
                sim_days.unwrap_or(m.pretrain_sim_days) as usize,
                m.sim_explore,
                m.seed,
            )?;
            let tok_path = tokenizer
                .or_else(|| (!m.tokenizer.is_empty()).then(|| PathBuf::from(&m.tokenizer)));
            let tok: Arc<dyn Tokenizer> = match &tok_path {
                Some(p) => Arc::new(HfTokenizer::from_file(p)?),
                None => Arc::new(ByteTokenizer),
            };
            let name = template.map_or(m.template, Into::into);
            let formats = [Task::Mask, Task::Direct]
                .map(|t| PromptFormat::new(Template::new(name, t, steps), tok.clone()));
            let [mask_f, direct_f] = formats;
            let (mask_f, direct_f) = (mask_f?, direct_f?);
            let fs = [&mask_f, &direct_f];
            let mut train_ex = examples(&data.train, &fs, m.analysis_share, m.seed);
            train_ex.extend(examples(&sim, &fs, m.analysis_share, m.seed + 1));
            let val_ex = examples(&data.val, &fs, m.analysis_share, m.seed + 2);
            let (train_ex, val_ex) = limited(train_ex, val_ex, limit, m.seed);
            check_fits(&train_ex, m.max_positions as usize)?;
            let (model, vars) = Llama::init(base_config(&data.cfg, tok.as_ref()), m.seed)?;
            let epochs = epochs.unwrap_or(m.pretrain_epochs);
            let opts = train_options(&data.cfg, epochs, m.pretrain_learning_rate, LossOn::All);
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            if !quiet {
                eprintln!(
                    "pretraining a {}-parameter model on {} examples ({} record states, {} simulated) ...",
                    model.cfg.parameters(),
                    train_ex.len(),
                    data.train.len(),
                    sim.len()
                );
            }
            let curve = run_training(
                &model,
                &vars,
                &train_ex,
                &val_ex,
                &opts,
                quiet,
                "pretrain",
                &mut || model.save_dir(&out),
            )?;
            model.save_dir(&out)?;
            // transformers' AutoTokenizer and generate() read these beside config.json.
            match &tok_path {
                Some(p) => copy_tokenizer_files(p, &out)?,
                None => ByteTokenizer::write_hf_files(&out, model.cfg.max_position_embeddings)
                    .with_context(|| {
                        format!("writing the tokenizer files into {}", out.display())
                    })?,
            }
            write_curve(&out, "Base model pretraining (all tokens)", &curve)?;
            let params = model.cfg.parameters();
            let s = summarize(
                "pretrain",
                &out,
                params,
                params,
                train_ex.len(),
                val_ex.len(),
                &data,
                epochs,
                &curve,
                started.elapsed().as_secs_f64(),
            );
            print_summary(&out, &s, json)
        }
        LlmCmd::Finetune {
            base,
            task,
            out,
            epochs,
            limit,
            tokenizer,
            template,
            labels,
            json,
            quiet,
        } => {
            let started = Instant::now();
            let task: Task = task.into();
            let out =
                out.unwrap_or_else(|| PathBuf::from(format!("runs/llm/{}-lora", task.name())));
            let data = match labels {
                LabelFrom::Knn => llm_data(ctx)?,
                LabelFrom::Planner if task == Task::Mask => llm_data(ctx)?.with_planner_labels()?,
                LabelFrom::Planner => {
                    bail!("--labels planner: the planner labels feasible sets, the mask task's targets; the direct task learns the operators' levels (drop --labels or pass --task mask)")
                }
            };
            let m = &data.cfg.llm;
            let steps = m.prompt_steps as usize;
            let mut model = Llama::load_dir(&base)
                .with_context(|| format!("loading the base model from {}", base.display()))?;
            let (tok, _) = resolve_tokenizer(
                &data.cfg,
                tokenizer.as_deref(),
                Some(&base),
                model.cfg.vocab_size,
            )?;
            let tpl = Template::new(template.map_or(m.template, Into::into), task, steps);
            let format = PromptFormat::new(tpl, tok.clone())?;
            let lc = LoraConfig {
                base_model_name_or_path: Some(base.display().to_string()),
                ..LoraConfig::all_projections(m.lora_rank as usize, m.lora_alpha, m.lora_dropout)
            };
            let vars = lora::attach(&mut model, &lc, m.seed)?;
            let (mut train_states, mut val_states) = (data.train.clone(), data.val.clone());
            if m.sft_include_logged && task == Task::Mask {
                for (states, raw) in [
                    (&mut train_states, &data.train_logged),
                    (&mut val_states, &data.val_logged),
                ] {
                    for (s, logged) in states.iter_mut().zip(raw) {
                        s.mask = with_logged(s.mask, logged);
                    }
                }
            }
            let trainable: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
            let train_ex = examples(&train_states, &[&format], m.analysis_share, m.seed + 3);
            let val_ex = examples(&val_states, &[&format], m.analysis_share, m.seed + 4);
            let (train_ex, val_ex) = limited(train_ex, val_ex, limit, m.seed);
            check_fits(&train_ex, model.cfg.max_position_embeddings)?;
            let epochs = epochs.unwrap_or(m.epochs);
            let opts = train_options(&data.cfg, epochs, m.learning_rate, LossOn::Target);
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let curve = run_training(
                &model,
                &vars,
                &train_ex,
                &val_ex,
                &opts,
                quiet,
                "finetune",
                &mut || lora::save(&model, &lc, &out),
            )?;
            lora::save(&model, &lc, &out)?;
            write_adapter_format(&out, &tpl, tok.as_ref())?;
            write_curve(
                &out,
                &format!("LoRA fine-tuning, {} task (answer tokens)", task.name()),
                &curve,
            )?;
            let s = summarize(
                &format!("finetune ({})", task.name()),
                &out,
                model.cfg.parameters(),
                trainable,
                train_ex.len(),
                val_ex.len(),
                &data,
                epochs,
                &curve,
                started.elapsed().as_secs_f64(),
            );
            print_summary(&out, &s, json)
        }
        LlmCmd::Generate {
            day,
            step,
            model,
            top,
            max_tokens,
            json,
        } => {
            let cfg = ctx.config()?;
            let record = ctx.record(&cfg)?;
            let data = hvacrl_mask::dataset::Dataset::build(&record, &cfg);
            let Some(i) = data
                .samples
                .iter()
                .position(|s| s.date == day && s.step == step)
            else {
                let days: Vec<&str> = {
                    let mut d: Vec<&str> = data.samples.iter().map(|s| s.date.as_str()).collect();
                    d.dedup();
                    d
                };
                bail!(
                    "no recorded state on {day} at step {step}: the record's days are {} and a day's steps run 0..{}",
                    days.join(", "),
                    cfg.episodes.steps_per_episode()
                );
            };
            let (task, built) = model.build(&cfg)?;
            let lm = built.lm;
            let window = data.window(i);
            let out = lm.inspect(&window, top, max_tokens)?;
            if json {
                let v = serde_json::json!({
                    "day": day,
                    "step": step,
                    "task": task.name(),
                    "inspection": out,
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
                return Ok(());
            }
            println!(
                "prompt ({} tokens):\n{}",
                out.prompt_ids.len(),
                out.prompt_text
            );
            println!("first token, top {}:", out.first_top.len());
            for t in &out.first_top {
                println!("  {:>5}  {:>10.4}  {:?}", t.id, t.logit, t.text);
            }
            println!(
                "greedy, no grammar ({} tokens, {}):\n{}",
                out.greedy_ids.len(),
                if out.greedy_stopped_at_eos {
                    "ended at EOS"
                } else {
                    "stopped at the token limit"
                },
                out.greedy_text
            );
            println!("constrained (hvacrl's answer):\n{}", out.constrained_text);
            Ok(())
        }
        LlmCmd::Eval { model, json } => {
            let data = llm_data(ctx)?;
            let (task, built) = model.build(&data.cfg)?;
            let lm = built.lm;
            let states = data.eval_states();
            match task {
                Task::Mask => {
                    let q = mask_quality(&lm, &states)?;
                    if json {
                        println!("{}", serde_json::to_string_pretty(&q)?);
                        return Ok(());
                    }
                    println!(
                        "mask model on {} held-out states (days {}):",
                        q.states,
                        data.cfg.episodes.heldout_days.join(", ")
                    );
                    println!(
                        "  valid outputs            {:.1} %",
                        100.0 * q.valid_output_rate
                    );
                    println!(
                        "  logged action in mask    {:.1} %  (kNN teacher: {:.1} %; target >= 90 %)",
                        100.0 * q.logged_action_in_mask,
                        100.0 * q.logged_action_in_knn_mask
                    );
                    println!(
                        "  per-FCU exact set match  {:.1} %  ({})",
                        100.0 * q.fcu_exact_set_match,
                        q.fcu_exact_set_match_per_fcu
                            .iter()
                            .map(|v| format!("{:.0}", 100.0 * v))
                            .collect::<Vec<_>>()
                            .join(" ")
                    );
                    println!(
                        "  level precision / recall {:.1} % / {:.1} %",
                        100.0 * q.level_precision,
                        100.0 * q.level_recall
                    );
                    println!(
                        "  remaining action share   {:.2} %  (kNN: {:.2} %)",
                        100.0 * q.mean_remaining_share,
                        100.0 * q.knn_mean_remaining_share
                    );
                    println!("  decoding                 {:.0} masks/s", q.masks_per_s);
                }
                Task::Direct => {
                    let q = direct_quality(&lm, &states)?;
                    if json {
                        println!("{}", serde_json::to_string_pretty(&q)?);
                        return Ok(());
                    }
                    println!("direct-control model on {} held-out states:", q.states);
                    println!(
                        "  valid outputs              {:.1} %",
                        100.0 * q.valid_output_rate
                    );
                    println!(
                        "  per-FCU logged level match {:.1} %",
                        100.0 * q.fcu_level_accuracy
                    );
                    println!(
                        "  action inside kNN mask     {:.1} %",
                        100.0 * q.action_in_knn_mask
                    );
                    println!(
                        "  decoding                   {:.0} actions/s",
                        q.actions_per_s
                    );
                }
            }
            Ok(())
        }
    }
}

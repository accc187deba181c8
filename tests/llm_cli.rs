use crate::util::{assert_fails_naming, hvacrl, json, json_file, words, Scratch};

/// The embedded model answers every held-out state with a valid mask and a valid action.
#[test]
fn llm_eval_of_the_embedded_model_gives_only_valid_outputs() {
    let s = Scratch::new("llm-eval");
    let v = json(&hvacrl(&s.0, &["llm", "eval", "--json"]));
    assert_eq!(v["valid_output_rate"], 1.0, "{v}");
    assert_eq!(v["states"], 360, "{v}");
    for key in [
        "logged_action_in_mask",
        "fcu_exact_set_match",
        "level_precision",
        "level_recall",
        "mean_remaining_share",
    ] {
        let x = v[key].as_f64().unwrap_or(f64::NAN);
        assert!((0.0..=1.0).contains(&x), "{key} = {x}: {v}");
    }
    let v = json(&hvacrl(
        &s.0,
        &["llm", "eval", "--task", "direct", "--json"],
    ));
    assert_eq!(v["valid_output_rate"], 1.0, "{v}");
}

/// pretrain → finetune → eval on a few examples: the files a user gets, in the formats
/// Hugging Face and PEFT read, and a model that loads back and decodes.
#[test]
fn pretrain_then_finetune_then_eval_round_trip() {
    let s = Scratch::new("llm-train");
    let v = json(&hvacrl(
        &s.0,
        &words("llm pretrain --out base --limit 32 --epochs 1 --sim-days 1 --quiet --json"),
    ));
    assert_eq!(v["steps"], 2, "{v}");
    assert!(v["final_train_loss"].as_f64().unwrap().is_finite(), "{v}");
    for f in [
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "tokenizer_config.json",
        "generation_config.json",
        "curve.csv",
        "loss.png",
        "train.json",
    ] {
        assert!(s.path(&format!("base/{f}")).exists(), "{f}");
    }
    let v = json(&hvacrl(
        &s.0,
        &words(
            "llm finetune --base base --task mask --out lora --limit 16 --epochs 1 --quiet --json",
        ),
    ));
    assert_eq!(v["steps"], 1, "{v}");
    assert!(v["trainable_parameters"].as_u64().unwrap() < v["parameters"].as_u64().unwrap());
    let cfg = json_file(&s.path("lora/adapter_config.json"));
    assert_eq!(cfg["peft_type"], "LORA");
    assert_eq!(cfg["r"], 8);
    assert!(s.path("lora/adapter_model.safetensors").exists());
    let v = json(&hvacrl(
        &s.0,
        &words("llm eval --base base --adapter lora --json"),
    ));
    assert_eq!(v["valid_output_rate"], 1.0, "{v}");
    // a wrong directory is named
    let out = hvacrl(&s.0, &["llm", "eval", "--base", "nowhere"]);
    assert_fails_naming(&out, &["nowhere"]);
}

/// `llm generate` for the record's state of 2021-08-07 at step 30.
const GENERATE_AUG_07_STEP_30: [&str; 6] =
    ["llm", "generate", "--day", "2021-08-07", "--step", "30"];

/// `llm generate`: the prompt (BOS, header, window, answer mark), the first token's top
/// logits in order, the greedy continuation ending at EOS, and a constrained answer that
/// parses; a state the record does not have is named.
#[test]
fn llm_generate_shows_what_the_model_says_for_a_state() {
    let s = Scratch::new("llm-generate");
    let v = json(&hvacrl(
        &s.0,
        &[&GENERATE_AUG_07_STEP_30[..], &["--top", "5", "--json"]].concat(),
    ));
    let i = &v["inspection"];
    let ids: Vec<u64> = i["prompt_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(ids[0], 256, "BOS first: {v}");
    let text = i["prompt_text"].as_str().unwrap();
    assert!(
        text.starts_with("hvacrl: feasible fan-level sets") && text.ends_with("=>"),
        "{text}"
    );
    // every prompt byte is its own id after BOS
    assert_eq!(
        &ids[1..],
        text.bytes().map(u64::from).collect::<Vec<_>>().as_slice()
    );
    let top = i["first_top"].as_array().unwrap();
    assert_eq!(top.len(), 5);
    let logits: Vec<f64> = top.iter().map(|t| t["logit"].as_f64().unwrap()).collect();
    assert!(logits.windows(2).all(|w| w[0] >= w[1]), "{logits:?}");
    assert_eq!(i["greedy_stopped_at_eos"], true, "{v}");
    let answer = i["constrained_text"].as_str().unwrap();
    let parsed: serde_json::Value =
        serde_json::from_str(answer).expect("the constrained answer is JSON");
    assert!(parsed["recommendations"]["FCU_7"].is_array(), "{answer}");
    let out = hvacrl(
        &s.0,
        &["llm", "generate", "--day", "2021-09-01", "--step", "3"],
    );
    assert_fails_naming(&out, &["2021-09-01", "2021-08-07"]);
}

/// A real vocabulary from the command line, end to end: a base pretrained over a
/// byte-level BPE tokenizer of Llama 3's shape (the 2,048-token fixture of
/// `llm/tests/fixtures/bpe`) with the `paper` template, LoRA fine-tuned, evaluated,
/// inspected and served by `hvacrl mask-service`, each finding the tokenizer in the base
/// directory; decoding the adapter with another template is refused by name.
#[test]
fn a_bpe_vocabulary_with_the_paper_template_trains_decodes_and_serves() {
    let s = Scratch::new("llm-bpe");
    let tok = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("llm/tests/fixtures/bpe/tokenizer.json");
    let tok = tok.to_str().unwrap();
    let mut pretrain = words(
        "llm pretrain --out base --template paper --limit 8 --epochs 1 --sim-days 1 --quiet --json",
    );
    pretrain.extend(["--tokenizer", tok]);
    let v = json(&hvacrl(&s.0, &pretrain));
    assert_eq!(v["steps"], 1, "{v}");
    let cfg = json_file(&s.path("base/config.json"));
    assert_eq!(cfg["vocab_size"], 2048, "{cfg}");
    assert_eq!(cfg["bos_token_id"], 0, "<|begin_of_text|>: {cfg}");
    assert!(
        s.path("base/tokenizer.json").exists() && s.path("base/tokenizer_config.json").exists()
    );
    let v = json(&hvacrl(
        &s.0,
        &words("llm finetune --base base --out lora --template paper --limit 8 --epochs 1 --quiet --json"),
    ));
    assert_eq!(v["steps"], 1, "{v}");
    let format = json_file(&s.path("lora/hvacrl_format.json"));
    assert_eq!(format["template"], "paper", "{format}");
    let model = ["--base", "base", "--adapter", "lora", "--template", "paper"];
    let v = json(&hvacrl(
        &s.0,
        &[&["llm", "eval", "--json"][..], &model[..]].concat(),
    ));
    assert_eq!(v["valid_output_rate"], 1.0, "{v}");
    assert_eq!(v["states"], 360, "{v}");
    // The template the adapter was trained with is the one it decodes with.
    let out = hvacrl(
        &s.0,
        &["llm", "eval", "--base", "base", "--adapter", "lora"],
    );
    assert_fails_naming(&out, &["template paper", "--template paper"]);
    let state = [&GENERATE_AUG_07_STEP_30[..], &["--json"]].concat();
    let v = json(&hvacrl(&s.0, &[&state[..], &model[..]].concat()));
    // The same model named in the config serves every command without flags: the same
    // prompt, tokens and answers for the same state.
    s.write(
        "model.toml",
        "[llm]\nbase = \"base\"\nmask_adapter = \"lora\"\ntemplate = \"paper\"\n",
    );
    let by_config = json(&hvacrl(
        &s.0,
        &[&["--config", "model.toml"][..], &state[..]].concat(),
    ));
    assert_eq!(
        by_config, v,
        "the config's model answered differently from the flags'"
    );
    let i = &v["inspection"];
    assert_eq!(i["prompt_ids"][0], 0, "BOS = <|begin_of_text|>: {v}");
    let text = i["prompt_text"].as_str().unwrap();
    assert!(
        text.contains("Domain knowledge") && text.contains("assistant"),
        "{text}"
    );
    let answer = i["constrained_text"].as_str().unwrap();
    assert!(hvacrl_mask::parse_mask_output(answer).is_ok(), "{answer}");
    // Model flags with a source that has no model are refused, not ignored.
    let out = hvacrl(
        &s.0,
        &[
            "mask-service",
            "--run",
            &crate::mask_service::run_id("bpe-knn"),
            "--source",
            "knn",
            "--base",
            "base",
        ],
    );
    assert_fails_naming(&out, &["--base", "--source llm"]);
    // The mask service decodes with it too.
    s.write(
        "c.toml",
        "[mask_service]\nsource = \"llm\"\nrequest_timeout_ms = 5000\n",
    );
    let run = crate::mask_service::run_id("bpe");
    let service = crate::mask_service::spawn_service(&s, "c.toml", &run, &model);
    let out = hvacrl(
        &s.0,
        &[
            "--config", "c.toml", "mask", "request", "--run", &run, "--count", "8", "--batch", "4",
            "--json",
        ],
    );
    drop(service);
    let rep = json(&out);
    assert_eq!(rep["sources"]["llm"], 8, "{rep}");
}

#!/usr/bin/env python3
"""Regenerate the Hugging Face interop fixtures under llm/tests/fixtures/hf/.

Each fixture is a tiny random Llama (or a PEFT adapter on it) saved by transformers / peft
themselves, with the logits transformers computes for a few prompts. hvacrl's test
`llm/tests/hf_fixtures.rs` loads the same files and must reproduce the logits to
1e-4, without torch.

    python3 -m venv /tmp/hfenv && /tmp/hfenv/bin/pip install torch transformers peft
    /tmp/hfenv/bin/python tools/hf_fixtures.py

Fixtures:
  llama3-bias/        transformers >= 5 layout: `rope_parameters` with Llama-3.1 `llama3`
                      scaling (a band of kept, blended and divided frequencies at these
                      positions), attention and MLP biases (random, not zero), an untied head,
                      grouped-query attention; weights stored as f16.
  llama3-bias/lora-patterns/  a PEFT LoRA adapter with `rank_pattern` and `alpha_pattern`
                      (three different scales), random B (non-zero delta), rsLoRA off.
  llama3-bias/lora-regex/     a PEFT LoRA adapter whose `target_modules` is a regular
                      expression (peft's string form), layers 0 only via the regex.
  logits.json         per fixture and prompt: the token ids and the logits of the last
                      three positions.
"""
import json
import os
import sys

import torch
import transformers
import peft
from transformers import LlamaConfig, LlamaForCausalLM
from peft import LoraConfig, get_peft_model, PeftModel

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "llm", "tests", "fixtures", "hf")

torch.manual_seed(20261218)
VOCAB = 64
PROMPTS = [
    [1, 5, 9, 2, 33],
    [7, 7, 8, 40, 41, 42, 3, 0, 63, 12, 19, 25, 30, 31, 2, 60, 11],
    [int(x) for x in torch.randint(0, VOCAB, (48,))],
]


def last_logits(model):
    out = []
    with torch.no_grad():
        for ids in PROMPTS:
            logits = model(torch.tensor([ids])).logits[0]
            out.append({"ids": ids, "last3": logits[-3:].tolist()})
    return out


def main():
    base_dir = os.path.join(OUT, "llama3-bias")
    cfg = LlamaConfig(
        vocab_size=VOCAB,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=1024,
        rms_norm_eps=1e-5,
        tie_word_embeddings=False,
        attention_bias=True,
        mlp_bias=True,
        # head_dim 16: wavelengths 6.3, 20, 63, 199, 628, ... against 512 / 4 = 128 and
        # 512 / 1 = 512: three kept, one blended, four divided by the factor.
        rope_parameters={
            "rope_type": "llama3",
            "rope_theta": 10000.0,
            "factor": 8.0,
            "low_freq_factor": 1.0,
            "high_freq_factor": 4.0,
            "original_max_position_embeddings": 512,
        },
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=0,
    )
    model = LlamaForCausalLM(cfg)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(".bias"):
                p.copy_(torch.randn_like(p) * 0.1)
            elif "norm" in name:
                p.copy_(1.0 + torch.randn_like(p) * 0.1)
            else:
                p.copy_(torch.randn_like(p) * 0.2)
            # Stored as f16: round here so both sides compute on the same weights.
            p.copy_(p.half().float())
    model.eval()
    model.save_pretrained(base_dir, safe_serialization=True)
    # f16 on disk (loaded back as f32 by both sides).
    from safetensors.torch import load_file, save_file

    st = os.path.join(base_dir, "model.safetensors")
    save_file({k: v.half().contiguous() for k, v in load_file(st).items()}, st, metadata={"format": "pt"})
    logits = {"transformers": transformers.__version__, "peft": peft.__version__, "torch": torch.__version__}
    logits["llama3-bias"] = last_logits(model)

    # The same weights with the scaling and the biases dropped: what a loader that ignored
    # them would compute (the test checks the fixture tells them apart).
    plain_cfg = LlamaConfig(**{**cfg.to_dict(), "rope_parameters": {"rope_type": "default", "rope_theta": 10000.0}})
    plain = LlamaForCausalLM(plain_cfg)
    plain.load_state_dict(model.state_dict())
    plain.eval()
    logits["llama3-bias-unscaled"] = last_logits(plain)

    adapters = {
        "lora-patterns": LoraConfig(
            r=4,
            lora_alpha=8,
            target_modules=["q_proj", "v_proj", "down_proj", "up_proj"],
            rank_pattern={"down_proj": 2, "model.layers.1.self_attn.q_proj": 6},
            alpha_pattern={"v_proj": 32, "layers.0.mlp.up_proj": 2},
            lora_dropout=0.0,
            init_lora_weights=False,
        ),
        "lora-regex": LoraConfig(
            r=4,
            lora_alpha=16,
            target_modules=r".*\.0\.(self_attn\.(k_proj|o_proj)|mlp\.gate_proj)",
            lora_dropout=0.0,
            init_lora_weights=False,
            use_rslora=True,
        ),
    }
    for name, lcfg in adapters.items():
        fresh = LlamaForCausalLM.from_pretrained(base_dir, torch_dtype=torch.float32)
        pm = get_peft_model(fresh, lcfg)
        with torch.no_grad():
            for n, p in pm.named_parameters():
                if "lora_" in n:
                    p.copy_((torch.randn_like(p) * 0.3).half().float())
        pm.eval()
        d = os.path.join(base_dir, name)
        pm.save_pretrained(d)
        os.remove(os.path.join(d, "README.md"))  # peft's model-card template
        # Not this machine's absolute path of the base (hvacrl's tests never read the
        # field; peft would resolve it from the working directory).
        cpath = os.path.join(d, "adapter_config.json")
        c = json.load(open(cpath))
        c["base_model_name_or_path"] = "llama3-bias"
        json.dump(c, open(cpath, "w"), indent=2, sort_keys=True)
        logits[name] = last_logits(pm)
        # Reload through peft from the files written, to check they say what was computed.
        again = PeftModel.from_pretrained(LlamaForCausalLM.from_pretrained(base_dir, torch_dtype=torch.float32), d)
        again.eval()
        for a, b in zip(last_logits(again), logits[name]):
            assert torch.allclose(torch.tensor(a["last3"]), torch.tensor(b["last3"]), atol=1e-5), name

    with open(os.path.join(OUT, "logits.json"), "w") as f:
        json.dump(logits, f)
    print("wrote", os.path.normpath(OUT))


if __name__ == "__main__":
    sys.exit(main())

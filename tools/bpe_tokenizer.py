#!/usr/bin/env python3
"""Build a byte-level BPE tokenizer of Llama 3's shape locally (no download).

Llama 3's pre-tokenizer regex and byte-level alphabet, its special tokens
(<|begin_of_text|>, <|end_of_text|>, <|start_header_id|>, <|end_header_id|>, <|eot_id|>,
<|finetune_right_pad_id|>), BPE merges trained on the given text files, and a
tokenizer_config.json naming BOS/EOS/PAD as Llama 3.1's does. With the paper template
(`--template paper`) hvacrl prompts a model on it as LLaMA-Factory's `llama3` template does.

    pip install tokenizers==0.21.4
    python tools/bpe_tokenizer.py --vocab-size 32768 --out runs/bpe32k \
        runs/labels-paper/train.jsonl ~/.cargo/registry/src

Directories are read recursively (*.rs, *.md, *.txt, *.jsonl, *.csv, *.toml), up to
--max-bytes of text in all. The trainer stops early when the text has no more pairs to
merge; the script then fails unless --allow-smaller, since the point is the vocabulary size.

With --fixture FILE it also writes, for the first rows of a `labels build --template paper`
export (the JSONL given first), the ids LLaMA-Factory 0.9.5 gives them: BOS, then the
user turn `<|start_header_id|>user<|end_header_id|>\\n\\n{instruction}\\n{input}<|eot_id|>
<|start_header_id|>assistant<|end_header_id|>\\n\\n` and the answer `{output}<|eot_id|>`,
each encoded whole without special tokens added (its `_convert_elements_to_ids`).
"""

import argparse
import json
import os
import sys

from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers

LLAMA3_PATTERN = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}{1,3}|"
    r" ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"
)
SPECIALS = [
    "<|begin_of_text|>",
    "<|end_of_text|>",
    "<|start_header_id|>",
    "<|end_header_id|>",
    "<|eot_id|>",
    "<|finetune_right_pad_id|>",
]
USER = "<|start_header_id|>user<|end_header_id|>\n\n{}<|eot_id|><|start_header_id|>assistant<|end_header_id|>\n\n"
EXTS = (".rs", ".md", ".txt", ".jsonl", ".csv", ".toml")


def texts(paths, max_bytes):
    total = 0
    for root in paths:
        files = [root]
        if os.path.isdir(root):
            files = sorted(
                os.path.join(d, f)
                for d, _, fs in os.walk(root)
                for f in fs
                if f.endswith(EXTS)
            )
        for f in files:
            try:
                with open(f, encoding="utf-8") as fh:
                    t = fh.read()
            except (UnicodeDecodeError, OSError):
                continue
            if f.endswith(".jsonl"):
                rows = [json.loads(line) for line in t.splitlines() if line.strip()]
                t = "\n".join(
                    r.get("instruction", "") + "\n" + r.get("input", "") + "\n" + r.get("output", "")
                    for r in rows
                )
            total += len(t)
            yield t
            if total >= max_bytes:
                return


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+", help="text files or directories")
    ap.add_argument("--vocab-size", type=int, default=32768)
    ap.add_argument("--max-bytes", type=int, default=200_000_000)
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--allow-smaller", action="store_true")
    ap.add_argument("--fixture", help="write LLaMA-Factory's ids for the first export rows here")
    ap.add_argument("--fixture-rows", type=int, default=6)
    ap.add_argument("--fixture-stride", type=int, default=97, help="take every n-th row")
    a = ap.parse_args()

    tok = Tokenizer(models.BPE(byte_fallback=False))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(LLAMA3_PATTERN), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=True, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel(add_prefix_space=True, trim_offsets=True, use_regex=True)
    trainer = trainers.BpeTrainer(
        vocab_size=a.vocab_size,
        min_frequency=2,
        special_tokens=SPECIALS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts(a.inputs, a.max_bytes), trainer=trainer)
    n = tok.get_vocab_size(with_added_tokens=True)
    if n < a.vocab_size and not a.allow_smaller:
        sys.exit(f"the text gave only {n} tokens, not {a.vocab_size}: give more text (or --allow-smaller)")
    os.makedirs(a.out, exist_ok=True)
    tok.save(os.path.join(a.out, "tokenizer.json"))
    cfg = {
        "tokenizer_class": "PreTrainedTokenizerFast",
        "bos_token": "<|begin_of_text|>",
        "eos_token": "<|eot_id|>",
        "pad_token": "<|finetune_right_pad_id|>",
        "model_max_length": 131072,
        "clean_up_tokenization_spaces": False,
    }
    with open(os.path.join(a.out, "tokenizer_config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")
    print(f"{a.out}/tokenizer.json: {n} tokens")

    if a.fixture:
        bos = tok.token_to_id("<|begin_of_text|>")
        rows = []
        with open(a.inputs[0], encoding="utf-8") as fh:
            for i, line in enumerate(fh):
                if len(rows) == a.fixture_rows:
                    break
                if i % a.fixture_stride:
                    continue
                r = json.loads(line)
                user = USER.format(r["instruction"] + "\n" + r["input"])
                rows.append(
                    {
                        "instruction": r["instruction"],
                        "input": r["input"],
                        "output": r["output"],
                        "prompt_ids": [bos] + tok.encode(user, add_special_tokens=False).ids,
                        "answer_ids": tok.encode(r["output"] + "<|eot_id|>", add_special_tokens=False).ids,
                    }
                )
        with open(a.fixture, "w") as f:
            json.dump({"llamafactory": "0.9.5 template llama3 (Alpaca: instruction + \"\\n\" + input)", "rows": rows}, f)
            f.write("\n")
        print(f"{a.fixture}: {len(rows)} rows")


if __name__ == "__main__":
    main()

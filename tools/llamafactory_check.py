#!/usr/bin/env python3
"""Check hvacrl's `paper` template against LLaMA-Factory's own code (not a copy of it).

    pip install llamafactory==0.9.5        # brings torch and transformers
    python tools/llamafactory_check.py llm/tests/fixtures/bpe
    # and, for states hvacrl prompted itself (`hvacrl llm generate … --template paper --json`):
    python tools/llamafactory_check.py BASE_DIR --export runs/labels-paper --generated 'gen-*.json'

First form: the fixture's rows (`llamafactory_rows.json`, written by tools/bpe_tokenizer.py
with the `tokenizers` library) must get the same prompt and answer ids from LLaMA-Factory's
`llama3` template (`encode_oneturn` on the Alpaca row as its converter builds it:
instruction + "\\n" + input). Second form: each `llm generate` JSON's prompt ids must equal
LLaMA-Factory's for the export row whose input is in that prompt. Exit 1 on any difference.
"""

import argparse
import glob
import json
import sys

from transformers import AutoTokenizer
from llamafactory.data import get_template_and_fix_tokenizer
from llamafactory.hparams import DataArguments
import llamafactory


def encode(template, tok, row):
    messages = [
        {"role": "user", "content": row["instruction"] + "\n" + row["input"]},
        {"role": "assistant", "content": row["output"]},
    ]
    return template.encode_oneturn(tok, messages)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tokenizer_dir", help="a directory with tokenizer.json and tokenizer_config.json")
    ap.add_argument("--generated", nargs="+", default=[], help="`hvacrl llm generate --json` outputs (globs)")
    ap.add_argument("--export", help="a `labels build --template paper` directory (with generated)")
    a = ap.parse_args()
    tok = AutoTokenizer.from_pretrained(a.tokenizer_dir)
    template = get_template_and_fix_tokenizer(tok, DataArguments(template="llama3"))
    bad = 0
    if not a.generated:
        rows = json.load(open(f"{a.tokenizer_dir}/llamafactory_rows.json"))["rows"]
        for k, r in enumerate(rows):
            p, ans = encode(template, tok, r)
            if p != r["prompt_ids"] or ans != r["answer_ids"]:
                bad += 1
                print(f"row {k}: differs ({len(p)} / {len(r['prompt_ids'])} prompt ids)")
        n = len(rows)
    else:
        rows = []
        for split in ["train", "val", "test"]:
            rows += [json.loads(line) for line in open(f"{a.export}/{split}.jsonl")]
        files = sorted(f for g in a.generated for f in glob.glob(g))
        for f in files:
            g = json.load(open(f))["inspection"]
            hits = [r for r in rows if r["input"] in g["prompt_text"]]
            if not hits:
                sys.exit(f"{f}: no export row's input is in its prompt")
            p, _ = encode(template, tok, hits[0])
            if p != g["prompt_ids"]:
                bad += 1
                print(f"{f}: differs ({len(p)} / {len(g['prompt_ids'])} prompt ids)")
        n = len(files)
    print(f"llamafactory {llamafactory.__version__}, template llama3: {n - bad} of {n} equal")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()

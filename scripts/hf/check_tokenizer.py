#!/usr/bin/env python3
"""Opens a micro-VLA `tokenizer.json` with Hugging Face `tokenizers` and encodes texts.

  python3 scripts/hf/check_tokenizer.py crates/gvla-policy/tests/fixtures/hf_tokenizer

Reads DIR/tokenizer.json and DIR/texts.json (a list of chains of thought, written by the
Rust test `tokens::hf_tests`), writes DIR/python_ids.json ([{"text", "ids"}]). The Rust
test checks those ids against `Tokenizer::encode_text`, so CI needs no Python; rerun
this after the vocabulary format changes. Needs `pip install tokenizers`.
"""

import json
import sys
from pathlib import Path

from tokenizers import Tokenizer


def main():
    d = Path(sys.argv[1])
    tok = Tokenizer.from_file(str(d / "tokenizer.json"))
    texts = json.loads((d / "texts.json").read_text())
    out = [{"text": t, "ids": tok.encode(t, add_special_tokens=False).ids} for t in texts]
    (d / "python_ids.json").write_text(json.dumps(out, indent=1) + "\n")
    print(f"encoded {len(out)} texts with tokenizers; vocab size {tok.get_vocab_size()}")


if __name__ == "__main__":
    main()

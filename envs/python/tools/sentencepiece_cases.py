"""Tokenizer cases from the real SentencePiece library, for tests/tokenizer.rs.

    python envs/python/tools/sentencepiece_cases.py OUT_DIR

Trains small BPE models with the `sentencepiece` trainer on LIBERO's instructions (read from
tasks/fixtures/openpi/*.json) and a few hundred generated sentences, then writes
OUT_DIR/cases.json: for each model its file and, for each test text, `encode(text)` as
SentencePiece gives it (no BOS/EOS). Models:
  gemma_like: Gemma's settings (byte fallback, split digits, user-defined `<locNNNN>` and
              `<segNNN>` pieces, identity normaliser, no dummy prefix, whitespace kept);
  defaults:   the trainer's whitespace rules (dummy prefix, extra whitespace removed), identity
              normaliser, no byte fallback (unknown characters become <unk>).
"""
import glob
import json
import os
import random
import sys

import sentencepiece as spm

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))


def instructions():
    out = []
    for path in sorted(glob.glob(os.path.join(ROOT, "tasks", "fixtures", "openpi", "*.json"))):
        with open(path) as f:
            out += [t["task_name"].replace("_", " ") for t in json.load(f)["tasks"]]
    return sorted(set(out))


def corpus(instr):
    rng = random.Random(0)
    words = sorted({w for s in instr for w in s.split()})
    lines = list(instr)
    extras = ["café", "naïve", "Übung", "größer", "日本語", "テキスト", "ロボット", "🤖", "🍎", "—", "…", "(", ")", "!", "?", ",", "'", '"']
    for _ in range(400):
        n = rng.randint(3, 12)
        toks = [rng.choice(words) if rng.random() < 0.8 else str(rng.randint(0, 2026)) for _ in range(n)]
        if rng.random() < 0.3:
            toks.insert(rng.randint(0, len(toks)), rng.choice(extras))
        if rng.random() < 0.2:
            toks.insert(0, f"<loc{rng.randint(0, 15):04d}>")
        lines.append(" ".join(toks))
    return lines


def texts(instr):
    t = list(instr)
    t += [
        "",
        " ",
        "pick up the 3 bowls and put them on plate 12",
        "put 2026 items in box 007, then 1.5 more",
        "Hello, world! (a test) - 'quotes' and \"double quotes\"; a: b? c...",
        "café naïve Übung größer",
        "日本語のテキスト ロボット",
        "🤖 pick the 🍎 up 👍🏽",
        "  two  spaces   and more   ",
        " leading space",
        "trailing space ",
        "tab\tand\nnewline",
        "<loc0003><loc0012> the bowl <seg007>",
        "<loc0003>pick<loc9999>",
        "PICK UP THE BOWL",
        "▁already▁escaped",
        "zzzz qqqq xyzzy",
        "a",
        "12345678901234567890",
    ]
    return t


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    instr = instructions()
    if not instr:
        raise SystemExit("no LIBERO instructions found under tasks/fixtures/openpi")
    train = os.path.join(out_dir, "corpus.txt")
    with open(train, "w") as f:
        f.write("\n".join(corpus(instr)) + "\n")
    user = [f"<loc{i:04d}>" for i in range(16)] + [f"<seg{i:03d}>" for i in range(8)]
    models = {
        "gemma_like": dict(
            byte_fallback=True, split_digits=True, user_defined_symbols=user, add_dummy_prefix=False,
            remove_extra_whitespaces=False, allow_whitespace_only_pieces=True, character_coverage=0.995,
        ),
        "defaults": dict(byte_fallback=False, character_coverage=0.98),
    }
    out = {"models": {}, "cases": []}
    for name, opts in models.items():
        prefix = os.path.join(out_dir, name)
        spm.SentencePieceTrainer.train(
            input=train, model_prefix=prefix, model_type="bpe", vocab_size=600, normalization_rule_name="identity",
            pad_id=0, eos_id=1, bos_id=2, unk_id=3, num_threads=1, minloglevel=2, **opts,
        )
        sp = spm.SentencePieceProcessor(model_file=prefix + ".model")
        out["models"][name] = prefix + ".model"
        for t in texts(instr):
            case = {"model": name, "text": t, "ids": sp.encode(t)}
            # openpi's PaligemmaTokenizer.tokenize (max_len 48).
            prompt = sp.encode(t.strip().replace("_", " ").replace("\n", " "), add_bos=True) + sp.encode("\n")
            n = min(len(prompt), 48)
            case["prompt_ids"] = (prompt + [0] * 48)[:48]
            case["prompt_mask"] = [True] * n + [False] * (48 - n)
            out["cases"].append(case)
    with open(os.path.join(out_dir, "cases.json"), "w") as f:
        json.dump(out, f, ensure_ascii=False, indent=1)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: sentencepiece_cases.py OUT_DIR")
    main(sys.argv[1])

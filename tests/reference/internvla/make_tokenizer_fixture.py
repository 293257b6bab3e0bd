"""Reference values for robofl's prompt tokenization: a small byte-level BPE tokenizer of
the Qwen2 layout (NFC, the Qwen2 split regex, byte-level pre-tokenizer and decoder, the
special tokens of Qwen3-VL's prompt) trained here with the `tokenizers` package, and the
ids transformers gives for it called as upstream calls Qwen3-VL's tokenizer
(`max_length`, `padding="max_length"`, `padding_side="right"`, `truncation=True`, pad token
`<|endoftext|>`). Qwen's own tokenizer.json cannot be downloaded here. Run once, in the
throwaway venv of make_fixture.py:

    /tmp/ref-venv/bin/python tests/reference/internvla/make_tokenizer_fixture.py \\
        > tests/reference/internvla/make_tokenizer_fixture.out

Writes tokenizer.json and tokenizer_expected.json (texts, max_length, ids, masks).
"""
import json
import os

import tokenizers
import transformers
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast

OUT = os.path.dirname(os.path.abspath(__file__))
QWEN2_SPLIT = (r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"""
               r"""|\s*[\r\n]+|\s+(?!\S)|\s+""")
SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"]
CORPUS = [
    "pick up the red block and place it in the bowl",
    "open the top drawer, then push the button twice",
    "stack 3 cubes: blue on green on yellow",
    "put the mug's handle to the left; don't spill",
    "Insert the peg into the hole (carefully!)",
]
TEXTS = [
    "pick up the red block",
    "Open the drawer and put the 2 cubes inside, then close it!",
    "déplace la tasse",
    "",
    "stack 3 cubes: blue on green",
]
MAX_LENGTH = 12


def main():
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(QWEN2_SPLIT), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=SPECIAL,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(CORPUS, trainer)
    path = os.path.join(OUT, "tokenizer.json")
    tok.save(path)
    fast = PreTrainedTokenizerFast(tokenizer_file=path, pad_token="<|endoftext|>")
    encoded = fast(TEXTS, max_length=MAX_LENGTH, padding="max_length", padding_side="right", truncation=True)
    expected = {"texts": TEXTS, "max_length": MAX_LENGTH, "pad_token": "<|endoftext|>",
                "input_ids": encoded["input_ids"], "attention_mask": encoded["attention_mask"],
                "special_ids": {s: tok.token_to_id(s) for s in SPECIAL}}
    with open(os.path.join(OUT, "tokenizer_expected.json"), "w") as f:
        json.dump(expected, f, indent=1, ensure_ascii=False)
    print("tokenizers", tokenizers.__version__, "transformers", transformers.__version__,
          "vocab", tok.get_vocab_size())
    for text, ids in zip(TEXTS, encoded["input_ids"]):
        print(repr(text), ids)


if __name__ == "__main__":
    main()

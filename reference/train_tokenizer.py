#!/usr/bin/env python3
"""Train the tiny test tokenizer ``weights/tokenizer_tiny.json``.

    python reference/train_tokenizer.py [--out weights/tokenizer_tiny.json] [--vocab 480]

The released model uses the GPT-NeoX-20B tokenizer of mpt-1b-redpajama-200b-dolly with the
three tokens OpenFlamingo adds (robouniview/models/factory.py: ``add_special_tokens(
{"additional_special_tokens": ["<|endofchunk|>", "<image>"]})``, then ``{"pad_token":
"<PAD>"}``), so ``<|endofchunk|>``, ``<image>``, ``<PAD>`` are the last three ids (50277,
50278, 50279 in the real file). It cannot be downloaded here, so the tests use a small
tokenizer of the same kind, trained with the Python ``tokenizers`` library on the hand-written
CALVIN-style instructions below:

* the same pipeline as GPT-NeoX-20B's ``tokenizer.json``: NFC normaliser, ByteLevel
  pre-tokenizer (``add_prefix_space=False``, GPT-2 regex), byte-level BPE, ByteLevel
  post-processor (offsets only, adds no tokens) and ByteLevel decoder (the library writes
  the decoder's unused flags as ``add_prefix_space: true``; they do not affect decoding);
* ``<|endoftext|>`` is id 0 (a special token, as in GPT-NeoX), then the 256 byte symbols and
  the merges; ``<|endofchunk|>``, ``<image>``, ``<PAD>`` are added afterwards as special
  tokens and so take the last three ids.

The output depends only on the corpus, ``--vocab`` and the library version: BPE training in
``tokenizers`` breaks count ties by token ids and the byte alphabet is sorted, so two runs
write byte-identical files (checked by ``--check``, which trains twice in this process and
compares, and by running the script twice).
"""

import argparse
import hashlib
import sys
from pathlib import Path

import tokenizers
from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = "weights/tokenizer_tiny.json"
DEFAULT_VOCAB = 480  # before the three added tokens

EOS = "<|endoftext|>"
ADDED = ["<|endofchunk|>", "<image>", "<PAD>"]  # in OpenFlamingo's order: they get the last ids

# CALVIN-style instructions (the 34 CALVIN tasks, several phrasings each). Hand-written for
# this test tokenizer; not CALVIN's annotation files.
INSTRUCTIONS = [
    # rotate
    "rotate the red block to the right",
    "rotate the red block to the left",
    "rotate the blue block right",
    "rotate the blue block left",
    "rotate the pink block towards the right",
    "rotate the pink block towards the left",
    "turn the red block clockwise",
    "turn the blue block counterclockwise",
    "take the pink block and rotate it to the right",
    "grasp the red block and turn it left",
    # push
    "push the pink block to the left",
    "push the pink block to the right",
    "push the red block to the left",
    "push the red block to the right",
    "push the blue block to the left",
    "push the blue block to the right",
    "slide the red block towards the left side of the table",
    "nudge the blue block to the right",
    "go push the pink block right",
    "push the block into the drawer",
    "push the red block into the drawer",
    "sweep the blue block into the drawer",
    # slider
    "move the slider to the left",
    "move the slider to the right",
    "push the sliding door to the left side",
    "slide the door to the right",
    "pull the handle to move the door left",
    "grasp the door handle and slide it right",
    # drawer
    "open the drawer",
    "close the drawer",
    "pull the drawer open",
    "push the drawer shut",
    "grasp the drawer handle and open it",
    "go close the drawer",
    "slide the drawer closed",
    # lift
    "lift the red block from the slider",
    "lift the blue block from the slider",
    "lift the pink block from the slider",
    "lift the red block from the table",
    "lift the blue block from the table",
    "lift the pink block from the table",
    "pick up the red block from the drawer",
    "pick up the blue block in the drawer",
    "grasp the pink block in the drawer and lift it up",
    "take the red block off the table",
    "pick up the blue block lying on the table",
    "lift up the pink block in the sliding cabinet",
    # place
    "place the block in the sliding cabinet",
    "put the block in the slider",
    "place the grasped block in the drawer",
    "put the object into the drawer",
    "store the block inside the sliding cabinet",
    "place the block on the table",
    "drop the block in the drawer",
    # stack / unstack
    "stack the blocks",
    "stack the block on top of the other block",
    "place the block on top of another block",
    "put the red block on the blue block",
    "unstack the blocks",
    "take the top block off the stack",
    "remove the block from the top of the other block",
    "collapse the stacked blocks",
    # lightbulb
    "turn on the lightbulb",
    "turn off the lightbulb",
    "switch on the yellow light",
    "switch off the yellow lamp",
    "move the switch up to turn on the light bulb",
    "push the switch down to turn off the bulb",
    # led
    "turn on the led",
    "turn off the led",
    "press the button to turn on the green light",
    "press the button to switch off the led light",
    "toggle the green led",
    "push down the button to light the led",
    # longer, composed instructions
    "first open the drawer and then put the blue block inside it",
    "carefully lift the pink block from the sliding cabinet and place it on the table",
    "turn on the led and then turn off the lightbulb",
    "move the slider all the way to the left, then push the red block to the right",
    "rotate the blue block 90 degrees to the left",
    "push the red block 10 cm to the right!",
    "Open the drawer.",
    "Place the pink block in the sliding cabinet, please.",
]


def build(vocab_size: int) -> Tokenizer:
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=True, use_regex=True)
    tok.post_processor = processors.ByteLevel(add_prefix_space=False, trim_offsets=True, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=1,
        special_tokens=[EOS],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(INSTRUCTIONS, trainer=trainer)
    base = tok.get_vocab_size(with_added_tokens=True)
    n = tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in ADDED])
    assert n == len(ADDED)
    ids = [tok.token_to_id(t) for t in ADDED]
    size = tok.get_vocab_size(with_added_tokens=True)
    assert tok.token_to_id(EOS) == 0, "<|endoftext|> must be id 0"
    assert ids == list(range(size - 3, size)) and ids[0] == base, f"added tokens not last: {ids}, size {size}"
    return tok


def check_behaviour(tok: Tokenizer) -> None:
    """The properties the engine relies on (docs/model.md §6)."""
    enc = tok.encode("<image>push the pink block to the left<|endofchunk|><|endoftext|>")
    ids = enc.ids
    assert ids[0] == tok.token_to_id("<image>")
    assert ids[-2:] == [tok.token_to_id("<|endofchunk|>"), tok.token_to_id("<|endoftext|>")]
    # No BOS, and the post-processor adds nothing (the engine encodes without special tokens).
    prompt = "<image>open the drawer<|endofchunk|><|endoftext|>"
    assert tok.encode(prompt, add_special_tokens=False).ids == tok.encode(prompt).ids
    # Round trip through the byte-level decoder.
    for s in INSTRUCTIONS:
        assert tok.decode(tok.encode(s).ids) == s, s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=DEFAULT_OUT, help="a relative path is taken from the repository root")
    ap.add_argument("--vocab", type=int, default=DEFAULT_VOCAB, help="BPE vocabulary before the 3 added tokens")
    ap.add_argument("--check", action="store_true", help="train twice and require identical JSON")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if not out.is_absolute():
        out = REPO_ROOT / out

    assert len(set(INSTRUCTIONS)) == len(INSTRUCTIONS)
    tok = build(args.vocab)
    text = tok.to_str(pretty=True) + "\n"
    if args.check:
        again = build(args.vocab).to_str(pretty=True) + "\n"
        assert again == text, "BPE training is not deterministic"
    check_behaviour(Tokenizer.from_str(text))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(text.encode("utf-8"))
    size = tok.get_vocab_size(with_added_tokens=True)
    print(f"tokenizers {tokenizers.__version__}: {len(INSTRUCTIONS)} instructions, vocab {size} "
          f"(<|endoftext|> 0, " + ", ".join(f"{t} {tok.token_to_id(t)}" for t in ADDED) + ")")
    data = text.encode("utf-8")
    print(f"{out} {len(data)} bytes md5 {hashlib.md5(data).hexdigest()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

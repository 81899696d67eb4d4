"""Offline tokenizers for the `tiny` backbone, built with the `tokenizers` library from an embedded corpus.

The real presets ship their own tokenizers (FlanT5's SentencePiece, Vicuna's LLaMA tokenizer, the Q-former's
`bert-base-uncased`). The tiny backbone has no hub to download from, so we build small ones here from a fixed
English corpus embedded below:

- the LLM tokenizer is a byte-level BPE (GPT-2 style), so *any* text tokenizes without an unknown token; T5-like
  it appends `</s>` (pad id 0, as T5's decoder start), LLaMA-like it prepends `<s>`;
- the Q-former tokenizer is BERT-like (lower-casing, accent-stripping BERT normalizer, WordPiece,
  `[CLS] ... [SEP]`), as the Q-former's own `bert-base-uncased`; characters outside its alphabet become `[UNK]`.

Deviation on purpose: `tokenizers`' own trainers break frequency ties through hash maps, so two runs can give
different vocabularies (we saw it with WordPiece). We learn the BPE merges and the WordPiece vocabulary here, in
plain Python with explicit tie-breaking, and hand them to `tokenizers` models: same code -> same tokenizer.json.

This module does not import `transformers`; pipeline/vlm/tiny.py wraps these objects in HF fast tokenizers and
saves them with the backbone.
"""

from __future__ import annotations

import hashlib
import string
from collections import Counter, defaultdict
from collections.abc import Iterator
from typing import Literal

from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors

LLM_VOCAB_SIZE = 1024
QFORMER_VOCAB_SIZE = 1024

T5_SPECIALS = ("<pad>", "</s>", "<unk>")  # ids 0, 1, 2 as in T5
LLAMA_SPECIALS = ("<unk>", "<s>", "</s>")  # ids 0, 1, 2 as in LLaMA
BERT_SPECIALS = ("[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]")

# A fixed English corpus: R2R-style instructions, descriptions of rooms and the prompt vocabulary of NavGPT-2.
_SENTENCES = (
    "Walk past the dining table and turn left into the kitchen.",
    "Go up the stairs and stop at the top next to the plant.",
    "Exit the bedroom, turn right and walk down the hallway to the bathroom.",
    "Turn around and go through the open door on your left.",
    "Walk straight ahead until you reach the couch, then wait there.",
    "Head towards the fireplace and stop in front of the armchair.",
    "Leave the office and take a sharp right toward the glass doors.",
    "Go down the steps, pass the piano and enter the living room.",
    "Move forward between the two pillars and stop by the window.",
    "Turn slightly left, walk along the rug and stop near the bookshelf.",
    "You are navigating in an indoor environment given the instruction.",
    "The navigable locations are listed below; please choose the next direction.",
    "Candidate 0, facing 30.00 degrees, front. Candidate 1, facing -120.50 degrees, left.",
    "Candidate 2, facing 95.25 degrees, right. Candidate 3, facing 180.00 degrees, rear.",
    "I can see a staircase in front of me and a door to my right, so I should go up the stairs.",
    "The instruction says to walk past the kitchen; the kitchen is on my left, so I choose candidate 1.",
    "There is a long corridor with paintings on the walls and a lamp at the end.",
    "A white sofa faces a television; behind it a sliding door opens onto a balcony.",
    "The bathroom has a sink, a mirror, a shower and a towel rack next to the toilet.",
    "In the laundry room there is a washing machine under a shelf with baskets.",
    "Stop at the bottom of the staircase, just before the front door of the house.",
    "Continue through the archway, passing the wine rack on your right side.",
    "Wait in the doorway of the second bedroom on the left, opposite the closet.",
    "Enter the garage and stop beside the red car parked near the workbench.",
    "Navigate to the patio outside, where chairs surround a round wooden table.",
    "My previous action moved me closer to the bedroom; now the bed is directly ahead of me.",
    "Based on the given instruction, I have already passed the sofa, so my next step is to turn right.",
    "The hallway is narrow and dark, with framed photographs, a radiator and a small rug.",
    "Describe the scene in this view: what objects, rooms and doors are visible from here?",
)
_VERBS = ("walk", "go", "turn", "head", "move", "continue", "stop", "wait", "enter", "exit", "pass", "climb")
# _PLACES in this order: the corpus, and so the tokenizers built from it, depend on it
_ROOMS = ("kitchen", "bedroom", "bathroom", "hallway", "living room", "dining room", "office", "staircase")
_FIXTURES = ("stairs", "door", "doorway", "window")
_FURNITURE = ("table", "chair", "couch", "bed", "sink", "mirror", "rug", "lamp")
_FURNISHINGS = ("plant", "painting", "shelf", "closet", "counter", "fridge", "oven", "island")
_OUTSIDE = ("balcony", "porch")
_PLACES = _ROOMS + _FIXTURES + _FURNITURE + _FURNISHINGS + _OUTSIDE
_RELATIONS = ("to the left of", "to the right of", "in front of", "behind", "next to", "past", "towards", "into")


def corpus() -> Iterator[str]:
    """The embedded training text, in a fixed order (sentences, then template sentences, then characters)."""
    yield from _SENTENCES
    for verb in _VERBS:
        for k, place in enumerate(_PLACES):
            for rel in _RELATIONS:
                other = _PLACES[(k * 7 + len(rel)) % len(_PLACES)]
                yield f"{verb.capitalize()} {rel} the {place} and then {verb} to the {other}."
    for n in range(0, 360, 7):
        yield f"facing {n}.{n % 100:02d} degrees, {-n}.{(n * 3) % 100:02d} degrees, {n / 10:.2f} meters"
    yield string.printable


def corpus_sha256() -> str:
    """Hash of the embedded corpus (part of the tiny backbone's identity)."""
    h = hashlib.sha256()
    for line in corpus():
        h.update(line.encode("utf-8") + b"\n")
    return h.hexdigest()


def learn_bpe(word_counts: dict[str, int], n_merges: int, min_count: int = 2) -> list[tuple[str, str]]:
    """Classic BPE (Sennrich et al. 2016) with a total order: most frequent pair first, ties by the pair itself."""
    words = [list(w) for w in sorted(word_counts)]
    freqs = [word_counts[w] for w in sorted(word_counts)]
    pair_counts: Counter[tuple[str, str]] = Counter()
    where: defaultdict[tuple[str, str], set[int]] = defaultdict(set)
    for i, symbols in enumerate(words):
        for pair in zip(symbols, symbols[1:], strict=False):
            pair_counts[pair] += freqs[i]
            where[pair].add(i)
    merges: list[tuple[str, str]] = []
    while len(merges) < n_merges and pair_counts:
        best = min(pair_counts, key=lambda p: (-pair_counts[p], p))
        if pair_counts[best] < min_count:
            break
        merges.append(best)
        for i in sorted(where.pop(best, ())):
            symbols = words[i]
            for pair in zip(symbols, symbols[1:], strict=False):  # remove this word's old pairs
                pair_counts[pair] -= freqs[i]
                if pair_counts[pair] <= 0:
                    del pair_counts[pair]
            merged, j = [], 0
            while j < len(symbols):
                if j + 1 < len(symbols) and (symbols[j], symbols[j + 1]) == best:
                    merged.append(symbols[j] + symbols[j + 1])
                    j += 2
                else:
                    merged.append(symbols[j])
                    j += 1
            words[i] = merged
            for pair in zip(merged, merged[1:], strict=False):
                pair_counts[pair] += freqs[i]
                where[pair].add(i)
    return merges


def build_llm_tokenizer(family: Literal["t5", "llama"] = "t5", vocab_size: int = LLM_VOCAB_SIZE) -> Tokenizer:
    """Byte-level BPE over the embedded corpus; T5-like (`... </s>`) or LLaMA-like (`<s> ...`) framing."""
    specials = T5_SPECIALS if family == "t5" else LLAMA_SPECIALS
    byte_level = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    counts: Counter[str] = Counter()
    for line in corpus():
        counts.update(piece for piece, _ in byte_level.pre_tokenize_str(line))
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    merges = learn_bpe(counts, vocab_size - len(specials) - len(alphabet))
    vocab = {tok: i for i, tok in enumerate([*specials, *alphabet, *(a + b for a, b in merges)])}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token=None, fuse_unk=False))
    tok.add_special_tokens(list(specials))
    tok.pre_tokenizer = byte_level
    tok.decoder = decoders.ByteLevel()
    if family == "t5":
        post = processors.TemplateProcessing(
            single="$A </s>", pair="$A </s> $B </s>", special_tokens=[("</s>", vocab["</s>"])]
        )
    else:
        post = processors.TemplateProcessing(
            single="<s> $A", pair="<s> $A <s> $B", special_tokens=[("<s>", vocab["<s>"])]
        )
    tok.post_processor = post
    return tok


def build_qformer_tokenizer(vocab_size: int = QFORMER_VOCAB_SIZE) -> Tokenizer:
    """BERT-like uncased WordPiece: specials, characters, `##`-characters, then corpus words by frequency."""
    normalizer = normalizers.BertNormalizer(clean_text=True, handle_chinese_chars=True, lowercase=True)
    pre = pre_tokenizers.BertPreTokenizer()
    counts: Counter[str] = Counter()
    for line in corpus():
        counts.update(piece for piece, _ in pre.pre_tokenize_str(normalizer.normalize_str(line)))
    chars = sorted(set(string.ascii_lowercase + string.digits + string.punctuation))
    base = [*BERT_SPECIALS, *chars, *("##" + c for c in chars)]
    words = sorted((w for w in counts if w not in base), key=lambda w: (-counts[w], w))
    vocab = {tok: i for i, tok in enumerate([*base, *words][:vocab_size])}
    tok = Tokenizer(models.WordPiece(vocab=vocab, unk_token="[UNK]", max_input_chars_per_word=100))
    tok.add_special_tokens(list(BERT_SPECIALS))
    tok.normalizer = normalizer
    tok.pre_tokenizer = pre
    tok.decoder = decoders.WordPiece(prefix="##")
    tok.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]",
        pair="[CLS] $A [SEP] $B:1 [SEP]:1",
        special_tokens=[("[CLS]", vocab["[CLS]"]), ("[SEP]", vocab["[SEP]"])],
    )
    return tok

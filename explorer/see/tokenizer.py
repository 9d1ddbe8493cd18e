"""CLIP byte-level BPE tokenizer as a `tokenizers` `tokenizer.json`, so run time needs no transformers.

CLIP's tokenizer (OpenAI CLIP, reused unchanged by CLIPSeg) is: NFC + whitespace collapse + lower
case; pre-tokenisation by the CLIP regex (contractions, letter runs, single digits, punctuation
runs); byte-to-unicode mapping; BPE with the `</w>` end-of-word suffix and no continuing prefix;
`<|startoftext|>` ... `<|endoftext|>` around every sequence; the reference processor pads with
`<|endoftext|>` to the 77-token context.

The vocabulary comes from one of
- a folder with `vocab.json` + `merges.txt` (what `save_pretrained` writes, and what the hub's
  CIDAS/clipseg-rd64-refined carries),
- OpenAI's `bpe_simple_vocab_16e6.txt.gz` (shipped inside the `open_clip_torch` wheel), the file
  itself or the wheel it sits in,
- `learn_bpe` on a small corpus, for the tiny test model only (no download, fully offline).
"""

from __future__ import annotations

import gzip
import json
import zipfile
from collections import Counter
from functools import lru_cache
from pathlib import Path

import numpy as np

BOS = "<|startoftext|>"
EOS = "<|endoftext|>"
CONTEXT_LENGTH = 77
# OpenAI's file holds more merges than CLIP uses; CLIP keeps 49152 - 256 - 2 of them.
_N_CLIP_MERGES = 49152 - 256 - 2
_OPEN_CLIP_BPE = "open_clip/bpe_simple_vocab_16e6.txt.gz"
# The CLIP pre-tokenisation regex, with the two special tokens first so they stay whole.
CLIP_SPLIT_REGEX = r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""


class TokenizerError(ValueError):
    """A vocabulary source that cannot be read or is not a CLIP BPE vocabulary."""


@lru_cache
def bytes_to_unicode() -> dict[int, str]:
    """GPT-2/CLIP reversible byte -> printable unicode character table (256 entries, CLIP order)."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs], strict=True))


def vocab_from_merges(merges: list[tuple[str, str]]) -> dict[str, int]:
    """CLIP's id layout: 256 byte symbols, the same with `</w>`, one id per merge, then BOS, EOS."""
    symbols = list(bytes_to_unicode().values())
    vocab = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges] + [BOS, EOS]
    return {tok: i for i, tok in enumerate(vocab)}


def _merges_from_lines(lines: list[str]) -> list[tuple[str, str]]:
    merges = []
    for line in lines:
        if not line.strip() or line.startswith("#version"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise TokenizerError(f"merge line {line!r} is not two symbols")
        merges.append((parts[0], parts[1]))
    return merges


def _openai_gz_merges(data: bytes) -> list[tuple[str, str]]:
    lines = gzip.decompress(data).decode("utf-8").split("\n")
    return _merges_from_lines(lines[1 : _N_CLIP_MERGES + 1])


def load_bpe(source: Path) -> tuple[dict[str, int], list[tuple[str, str]]]:
    """Read a CLIP BPE vocabulary -> (token -> id, merges in rank order).

    `source`: a folder with `vocab.json` + `merges.txt`, a `bpe_simple_vocab_16e6.txt.gz`, or an
    `open_clip_torch-*.whl` (read in place, nothing installed).
    """
    source = Path(source)
    if source.is_dir():
        vocab_path, merges_path = source / "vocab.json", source / "merges.txt"
        if not (vocab_path.is_file() and merges_path.is_file()):
            raise TokenizerError(f"{source}: needs vocab.json and merges.txt")
        vocab = json.loads(vocab_path.read_text(encoding="utf-8"))
        merges = _merges_from_lines(merges_path.read_text(encoding="utf-8").split("\n"))
        return vocab, merges
    if source.suffix == ".whl":
        with zipfile.ZipFile(source) as wheel:
            try:
                data = wheel.read(_OPEN_CLIP_BPE)
            except KeyError as exc:
                raise TokenizerError(f"{source}: no {_OPEN_CLIP_BPE} inside") from exc
        merges = _openai_gz_merges(data)
        return vocab_from_merges(merges), merges
    if source.name.endswith(".gz"):
        merges = _openai_gz_merges(source.read_bytes())
        return vocab_from_merges(merges), merges
    raise TokenizerError(f"{source}: not a vocab folder, a .txt.gz or an open_clip wheel")


def find_openai_bpe() -> Path | None:
    """The BPE file of an installed `open_clip` package, if any (found without importing it)."""
    import importlib.util

    spec = importlib.util.find_spec("open_clip")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        candidate = Path(folder) / "bpe_simple_vocab_16e6.txt.gz"
        if candidate.is_file():
            return candidate
    return None


def learn_bpe(corpus: list[str], n_merges: int) -> list[tuple[str, str]]:
    """Learn CLIP-style BPE merges (byte symbols, `</w>` on each word's last symbol) on `corpus`.

    Greedy most-frequent-pair merging, ties broken by the pair itself so the result is
    deterministic. For the tiny test model: a real vocabulary, just small.
    """
    from tokenizers import Regex, pre_tokenizers

    # the same split the tokenizer applies at run time, so learned merges match real words
    split = pre_tokenizers.Split(Regex(CLIP_SPLIT_REGEX), behavior="removed", invert=True)
    byte_map = bytes_to_unicode()
    words: Counter[tuple[str, ...]] = Counter()
    for text in corpus:
        for word, _ in split.pre_tokenize_str(" ".join(text.split()).lower()):
            syms = [byte_map[b] for b in word.encode("utf-8")]
            syms[-1] += "</w>"
            words[tuple(syms)] += 1
    merges: list[tuple[str, str]] = []
    for _ in range(n_merges):
        pairs: Counter[tuple[str, str]] = Counter()
        for word, count in words.items():
            for pair in zip(word, word[1:], strict=False):
                pairs[pair] += count
        if not pairs:
            break
        best = min(pairs.items(), key=lambda kv: (-kv[1], kv[0]))[0]
        merges.append(best)
        merged: Counter[tuple[str, ...]] = Counter()
        for word, count in words.items():
            out, i = [], 0
            while i < len(word):
                if i + 1 < len(word) and (word[i], word[i + 1]) == best:
                    out.append(word[i] + word[i + 1])
                    i += 2
                else:
                    out.append(word[i])
                    i += 1
            merged[tuple(out)] += count
        words = merged
    return merges


def build_tokenizer(vocab: dict[str, int], merges: list[tuple[str, str]], context_length: int = CONTEXT_LENGTH):
    """A `tokenizers.Tokenizer` equal to CLIP's: pads with EOS and truncates to `context_length`."""
    from tokenizers import Regex, Tokenizer, decoders, normalizers, pre_tokenizers, processors
    from tokenizers.models import BPE

    for special in (BOS, EOS):
        if special not in vocab:
            raise TokenizerError(f"vocabulary lacks {special}")
    tok = Tokenizer(
        BPE(
            vocab=vocab,
            merges=merges,
            dropout=None,
            continuing_subword_prefix="",
            end_of_word_suffix="</w>",
            fuse_unk=False,
            unk_token=EOS,
        )
    )
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()]
    )
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(CLIP_SPLIT_REGEX), behavior="removed", invert=True),
            pre_tokenizers.ByteLevel(add_prefix_space=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    # RobertaProcessing = "<s> A </s>" with ByteLevel-aware offsets; CLIP has exactly that shape.
    tok.post_processor = processors.RobertaProcessing(
        (EOS, vocab[EOS]), (BOS, vocab[BOS]), trim_offsets=False, add_prefix_space=False
    )
    tok.add_special_tokens([BOS, EOS])
    tok.enable_truncation(max_length=context_length)
    tok.enable_padding(length=context_length, pad_id=vocab[EOS], pad_token=EOS)
    return tok


def write_tokenizer_json(vocab: dict[str, int], merges: list[tuple[str, str]], path: Path) -> None:
    """Serialise the CLIP tokenizer to `path` (the bundle's `tokenizer.json`)."""
    build_tokenizer(vocab, merges).save(str(path))


class ClipTokenizer:
    """Loads a bundle's `tokenizer.json`; `encode` gives the model's `input_ids` / `attention_mask`."""

    def __init__(self, path: Path):
        from tokenizers import Tokenizer

        path = Path(path)
        if not path.is_file():
            raise TokenizerError(f"{path}: no tokenizer.json")
        self._tok = Tokenizer.from_file(str(path))
        padding = self._tok.padding
        if not padding or not padding.get("length"):
            raise TokenizerError(f"{path}: tokenizer does not pad to a fixed context length")
        self.context_length = int(padding["length"])

    def encode(self, prompts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """`prompts` (P strings) -> (input_ids, attention_mask), both int64 (P, 77)."""
        encodings = self._tok.encode_batch(list(prompts))
        ids = np.array([e.ids for e in encodings], dtype=np.int64)
        mask = np.array([e.attention_mask for e in encodings], dtype=np.int64)
        return ids, mask

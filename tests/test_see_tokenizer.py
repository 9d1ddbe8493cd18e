"""CLIP tokenizer.json: same ids as transformers' CLIPTokenizer built from the same vocabulary files."""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import numpy as np
import pytest

from explorer.see.tokenizer import (
    BOS,
    EOS,
    ClipTokenizer,
    TokenizerError,
    bytes_to_unicode,
    find_openai_bpe,
    learn_bpe,
    load_bpe,
    vocab_from_merges,
    write_tokenizer_json,
)
from explorer_tools.clipseg_export import TINY_CORPUS, TINY_MERGES

PROMPTS = [
    "white mineral",
    "Iron   VEIN",
    "a photo of a cat's toy, 123!",
    "magnesite?!",
    "ümlaut café naïve",
    "<|startoftext|> odd",
    "x",
]


def _write_vocab_folder(vocab, merges, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    return folder


def _real_bpe() -> Path | None:
    """OpenAI's BPE file from $EXPLORER_CLIP_BPE (file or open_clip wheel) or an installed open_clip."""
    env = os.environ.get("EXPLORER_CLIP_BPE")
    return Path(env) if env else find_openai_bpe()


def _parity(vocab, merges, tmp_path):
    transformers = pytest.importorskip("transformers", reason="parity needs transformers (the [export] extra)")
    folder = _write_vocab_folder(vocab, merges, tmp_path / "vocab")
    write_tokenizer_json(vocab, merges, tmp_path / "tokenizer.json")
    ours = ClipTokenizer(tmp_path / "tokenizer.json")
    ref = transformers.CLIPTokenizer.from_pretrained(str(folder))
    ids, mask = ours.encode(PROMPTS)
    expected = ref(PROMPTS, padding="max_length", max_length=77, return_tensors="np")
    np.testing.assert_array_equal(ids, expected["input_ids"])
    np.testing.assert_array_equal(mask, expected["attention_mask"])
    return ids, mask


def test_learned_vocab_matches_transformers(tmp_path):
    merges = learn_bpe(TINY_CORPUS, TINY_MERGES)
    vocab = vocab_from_merges(merges)
    ids, mask = _parity(vocab, merges, tmp_path)
    # merges were actually learned and used: frequent words become few tokens
    assert 50 < len(merges) <= TINY_MERGES
    assert mask[0].sum() <= 5


def test_real_clip_vocab_matches_transformers(tmp_path):
    bpe = _real_bpe()
    if bpe is None:
        pytest.skip(
            "no CLIP BPE file: set EXPLORER_CLIP_BPE to bpe_simple_vocab_16e6.txt.gz or an open_clip_torch wheel"
        )
    vocab, merges = load_bpe(bpe)
    assert len(vocab) == 49408 and vocab[BOS] == 49406 and vocab[EOS] == 49407
    ids, _ = _parity(vocab, merges, tmp_path)
    assert ids[0, :4].tolist() == [
        49406,
        1579,
        17692,
        49407,
    ]  # "white mineral" in CLIP's vocabulary


def test_encoding_layout_without_transformers(tmp_path):
    merges = learn_bpe(TINY_CORPUS, TINY_MERGES)
    vocab = vocab_from_merges(merges)
    write_tokenizer_json(vocab, merges, tmp_path / "tokenizer.json")
    tok = ClipTokenizer(tmp_path / "tokenizer.json")
    ids, mask = tok.encode(["iron vein", "word " * 200])
    assert ids.shape == mask.shape == (2, 77) and ids.dtype == np.int64
    n = int(mask[0].sum())
    assert ids[0, 0] == vocab[BOS] and ids[0, n - 1] == vocab[EOS]
    assert (ids[0, n:] == vocab[EOS]).all() and (mask[0, n:] == 0).all()
    assert ids[0, 1] == vocab["iron</w>"] and ids[0, 2] == vocab["vein</w>"]
    # long prompts are truncated to the context, still ending in EOS
    assert mask[1].all() and ids[1, -1] == vocab[EOS]


def test_vocab_folder_and_gz_give_the_same_vocabulary(tmp_path):
    merges = learn_bpe(TINY_CORPUS, 50)
    # an OpenAI-style gz: a header line, then merges
    gz = tmp_path / "bpe.txt.gz"
    gz.write_bytes(gzip.compress(("#version\n" + "\n".join(" ".join(m) for m in merges) + "\n").encode()))
    v_gz, m_gz = load_bpe(gz)
    folder = _write_vocab_folder(vocab_from_merges(merges), merges, tmp_path / "f")
    v_dir, m_dir = load_bpe(folder)
    assert m_gz == m_dir == merges and v_gz == v_dir
    assert len(v_gz) == 512 + 50 + 2 and len(bytes_to_unicode()) == 256


def test_bad_sources(tmp_path):
    with pytest.raises(TokenizerError, match="vocab.json"):
        load_bpe(tmp_path)
    (tmp_path / "x.txt").write_text("nope")
    with pytest.raises(TokenizerError, match="not a vocab folder"):
        load_bpe(tmp_path / "x.txt")
    with pytest.raises(TokenizerError, match="no tokenizer.json"):
        ClipTokenizer(tmp_path / "missing.json")

"""The suite's SentencePiece tokenizer: trained on the task instructions in π0.5 prompt form.

``tempofit_jax/assets/suite_tokenizer.model`` is made by :func:`train_suite_tokenizer` (see
``scripts/train.py --make-tokenizer``); PaliGemma's ids (pad 0, eos 1, bos 2, unk 3), digits one
per piece, so every state bin and every instruction word of the suite has a piece.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import sentencepiece as spm

from tempofit_jax.envs.config import TASK_NAMES, EnvConfig
from tempofit_jax.envs.tasks import TASKS
from tempofit_jax.models.tokenizer import pi05_prompt, train_sentencepiece

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets"
SUITE_TOKENIZER = ASSET_DIR / "suite_tokenizer.model"


def suite_instructions(tasks=TASK_NAMES) -> list[str]:
    """Every instruction text of the given tasks (in task order, unique)."""
    out: list[str] = []
    for name in tasks:
        for text in TASKS[name]().instructions(EnvConfig(task=name)):
            if text not in out:
                out.append(text)
    return out


def train_suite_tokenizer(path: str | os.PathLike = SUITE_TOKENIZER, vocab_size: int = 256, *,
                          state_dim: int = 4, samples_per_text: int = 64, seed: int = 0) -> int:
    """Train the suite tokenizer (BPE) on π0.5 prompts of every instruction with random states.

    BPE fills the vocabulary with whole words of the small corpus (a unigram model stops at
    ~100 pieces here); returns the vocabulary size.
    """
    rng = np.random.default_rng(seed)
    corpus = [pi05_prompt(t, rng.uniform(-1.05, 1.05, state_dim))
              for t in suite_instructions() for _ in range(samples_per_text)]
    return train_sentencepiece(corpus, vocab_size, path, model_type="bpe")


@dataclasses.dataclass(frozen=True)
class SuiteTokenizer:
    """A loaded SentencePiece model: ``encode(text) -> list[int]``, ``bos_id``, ``model_path``."""

    model_path: Path

    @classmethod
    def load(cls, path: str | os.PathLike = SUITE_TOKENIZER) -> "SuiteTokenizer":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"tokenizer model {path} does not exist (make it with "
                                    "`scripts/train.py --make-tokenizer` / train_suite_tokenizer)")
        return cls(path)

    @property
    def _sp(self) -> spm.SentencePieceProcessor:
        return _processor(str(self.model_path))

    def encode(self, text: str) -> list[int]:
        return list(self._sp.encode(text))

    @property
    def bos_id(self) -> int:
        return int(self._sp.bos_id())

    @property
    def vocab_size(self) -> int:
        return int(self._sp.vocab_size())


_PROCESSORS: dict[str, spm.SentencePieceProcessor] = {}


def _processor(path: str) -> spm.SentencePieceProcessor:
    # a read-only cache of loaded models keyed by path (loading is the only side effect)
    if path not in _PROCESSORS:
        _PROCESSORS[path] = spm.SentencePieceProcessor(model_file=path)
    return _PROCESSORS[path]

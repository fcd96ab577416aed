"""PaliGemma SentencePiece prompts for π0 / π0.5 (openpi ``PaligemmaTokenizer`` conventions).

* Text cleaning: ``text.strip().replace("_", " ").replace("\\n", " ")`` (openpi's; it does
  not lowercase: ``lowercase=True`` adds that, as openpi's FAST tokenizer does).
* π0: ``[<bos>] + encode(text) + encode("\\n")`` (the newline is the "start of answer").
* π0.5 (``discrete_state_input``): ``[<bos>] + encode(f"Task: {text}, State: {s};\\nAction: ")``
  with ``s`` the state digitized into 256 bins over [-1, 1]: ``np.digitize(x,
  np.linspace(-1, 1, 257)[:-1]) - 1`` joined by spaces (so x < -1 gives -1 and x >= 1 gives 255,
  exactly as openpi).
* Padding to ``max_token_len`` with id 0 and mask False. A longer prompt is an error unless
  ``truncate=True`` (openpi's behaviour: cut to ``max_token_len`` with a warning).

The PaliGemma model file (``paligemma_tokenizer.model``) is passed by path. ``train_sentencepiece``
trains a small tokenizer with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3) and
normalization (identity, no dummy prefix, digits split) for simulated tasks and tests.
"""

from __future__ import annotations

import io
import os
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import sentencepiece as spm

NUM_STATE_BINS = 256
PAD_ID = 0
# Characters always given to the trainer so every digit / template symbol has a piece.
DEFAULT_ALPHABET = "0123456789abcdefghijklmnopqrstuvwxyz ,.;:-!?'()\n"


def clean_text(text: str, *, lowercase: bool = False) -> str:
    """openpi's prompt cleaning: strip, underscores and newlines to spaces (optionally lowercase)."""
    if not isinstance(text, str):
        raise TypeError(f"prompt: expected str, got {type(text).__name__}")
    out = text.strip().replace("_", " ").replace("\n", " ")
    return out.lower() if lowercase else out


def discretize_state(state: np.ndarray) -> np.ndarray:
    """State in [-1, 1] -> int64 bin indices in [0, 255] (openpi's 256-bin digitization).

    Args:
      state: float array of any shape. NaN is an error; values below -1 give -1 and values at
        or above the last bin edge give 255, as openpi's ``np.digitize`` formula does.
    """
    x = np.asarray(state)
    if x.dtype.kind != "f":
        raise TypeError(f"state: expected a floating-point array, got dtype {x.dtype}")
    if np.isnan(x).any():
        raise ValueError(f"state: contains NaN at indices {np.argwhere(np.isnan(x)).tolist()[:5]}")
    bins = np.linspace(-1.0, 1.0, NUM_STATE_BINS + 1)[:-1]
    return np.digitize(x.astype(np.float64), bins=bins) - 1


def pi05_prompt(text: str, state: np.ndarray, *, lowercase: bool = False) -> str:
    """The π0.5 prompt string ``"Task: {text}, State: {bins};\\nAction: "`` for a 1-D state."""
    state = np.asarray(state)
    if state.ndim != 1:
        raise ValueError(f"state: expected a 1-D vector [state_dim], got shape {state.shape}")
    bins = " ".join(str(int(b)) for b in discretize_state(state))
    return f"Task: {clean_text(text, lowercase=lowercase)}, State: {bins};\nAction: "


class PaligemmaTokenizer:
    """Batch prompt tokenizer: ``tokenize(prompts, states) -> (tokens int32 [B,T], mask bool [B,T])``.

    Args:
      model_path: a SentencePiece ``.model`` file (PaliGemma's or one from ``train_sentencepiece``).
      max_token_len: T, the padded length (the model config's ``max_token_len``).
      discrete_state_input: True for π0.5's state-in-prompt format (``states`` required),
        False for π0 (``states`` must be None: π0 reads the state as a continuous token).
      truncate: cut over-long prompts to T with a warning (openpi) instead of raising.
      lowercase: lowercase the task text.
    """

    def __init__(self, model_path: str | os.PathLike, max_token_len: int, *, discrete_state_input: bool,
                 truncate: bool = False, lowercase: bool = False):
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"SentencePiece model {path} does not exist (the PaliGemma tokenizer "
                                    "cannot be downloaded here: pass the path of paligemma_tokenizer.model)")
        if not isinstance(max_token_len, int) or isinstance(max_token_len, bool) or max_token_len < 1:
            raise ValueError(f"max_token_len: expected a positive int, got {max_token_len!r}")
        try:
            self._sp = spm.SentencePieceProcessor(model_file=str(path))
        except (RuntimeError, OSError) as e:
            raise ValueError(f"{path}: not a SentencePiece model: {e}") from e
        if self._sp.bos_id() < 0:
            raise ValueError(f"{path}: the SentencePiece model has no <bos> piece")
        self.max_token_len = max_token_len
        self.discrete_state_input = bool(discrete_state_input)
        self.truncate = bool(truncate)
        self.lowercase = bool(lowercase)

    @classmethod
    def from_config(cls, model_path: str | os.PathLike, config, *, truncate: bool = False,
                    lowercase: bool = False) -> "PaligemmaTokenizer":
        """A tokenizer for a ``Pi0Config``: its ``max_token_len`` and ``discrete_state_input``.

        Raises if the SentencePiece vocabulary is larger than ``config.vocab_size`` (ids would
        fall outside the embedding table).
        """
        tok = cls(model_path, config.max_token_len, discrete_state_input=config.discrete_state_input,
                  truncate=truncate, lowercase=lowercase)
        if tok.vocab_size > config.vocab_size:
            raise ValueError(f"{model_path}: SentencePiece vocabulary has {tok.vocab_size} pieces but the model's "
                             f"embedding table has vocab_size={config.vocab_size}")
        return tok

    @property
    def vocab_size(self) -> int:
        return int(self._sp.vocab_size())

    @property
    def bos_id(self) -> int:
        return int(self._sp.bos_id())

    def encode_one(self, prompt: str, state: np.ndarray | None = None) -> list[int]:
        """Unpadded token ids of one prompt (``state``: 1-D, π0.5 only)."""
        if self.discrete_state_input:
            if state is None:
                raise ValueError("state: required for the π0.5 (discrete_state_input) prompt format")
            return [self.bos_id] + self._sp.encode(pi05_prompt(prompt, state, lowercase=self.lowercase))
        if state is not None:
            raise ValueError("state: this tokenizer builds π0 prompts (discrete_state_input=False); π0 reads the "
                             "state as a continuous token, so pass states=None")
        return [self.bos_id] + self._sp.encode(clean_text(prompt, lowercase=self.lowercase)) + self._sp.encode("\n")

    def tokenize(self, prompts: Sequence[str], states: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Tokenize and pad a batch.

        Args:
          prompts: B task strings.
          states: float [B, state_dim] in [-1, 1] (π0.5), or None (π0).

        Returns:
          tokens int32 [B, max_token_len] (padding id 0), mask bool [B, max_token_len].
        """
        if isinstance(prompts, str) or not isinstance(prompts, Sequence):
            raise TypeError(f"prompts: expected a list of str, got {type(prompts).__name__}")
        b = len(prompts)
        if states is not None:
            states = np.asarray(states)
            if states.ndim != 2 or states.shape[0] != b:
                raise ValueError(f"states: expected shape [B={b}, state_dim], got {states.shape}")
        elif self.discrete_state_input:
            raise ValueError(f"states: required (float [B={b}, state_dim]) for the π0.5 prompt format")
        t = self.max_token_len
        tokens = np.full((b, t), PAD_ID, np.int32)
        mask = np.zeros((b, t), bool)
        for i, prompt in enumerate(prompts):
            ids = self.encode_one(prompt, None if states is None else states[i])
            if len(ids) > t:
                if not self.truncate:
                    raise ValueError(f"prompts[{i}]: {len(ids)} tokens exceed max_token_len={t} "
                                     f"({prompt[:60]!r}); raise max_token_len or pass truncate=True")
                warnings.warn(f"prompts[{i}]: {len(ids)} tokens exceed max_token_len={t}; truncating", stacklevel=2)
                ids = ids[:t]
            tokens[i, : len(ids)] = ids
            mask[i, : len(ids)] = True
        return tokens, mask

    def decode(self, ids: Iterable[int]) -> str:
        return self._sp.decode([int(i) for i in ids])


def train_sentencepiece(texts: Iterable[str], vocab_size: int, out_path: str | os.PathLike, *,
                        alphabet: str = DEFAULT_ALPHABET, model_type: str = "unigram") -> int:
    """Train a small SentencePiece model with PaliGemma's special ids and save it atomically.

    Args:
      texts: training sentences (e.g. the task prompts, formatted as the policy will see them).
      vocab_size: upper bound on the vocabulary (the model config's ``vocab_size``); a small
        corpus may give fewer pieces (the actual size is returned).
      out_path: the ``.model`` file to write (temp file + rename).
      alphabet: characters always covered (digits, letters, template punctuation, ``\\n``).

    Ids: pad 0, eos 1, bos 2, unk 3, ``\\n`` 4; normalization "identity", no dummy prefix,
    digits split one per piece, as the Gemma / PaliGemma tokenizer does.
    """
    texts = [str(t) for t in texts]
    if not texts:
        raise ValueError("texts: need at least one training sentence")
    if not isinstance(vocab_size, int) or vocab_size < 8:
        raise ValueError(f"vocab_size: expected an int >= 8, got {vocab_size!r}")
    corpus = texts + [alphabet, alphabet.upper()]
    model = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(corpus), model_writer=model, vocab_size=vocab_size, model_type=model_type,
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, user_defined_symbols=["\n"], normalization_rule_name="identity",
        add_dummy_prefix=False, remove_extra_whitespaces=False, split_digits=True, character_coverage=1.0,
        hard_vocab_limit=False, minloglevel=2, num_threads=1)
    proto = model.getvalue()
    sp = spm.SentencePieceProcessor(model_proto=proto)
    if sp.vocab_size() > vocab_size:
        raise RuntimeError(f"trained vocabulary has {sp.vocab_size()} pieces > vocab_size={vocab_size}")
    from tempofit_jax.convert.atomic import atomic_path

    with atomic_path(out_path, force=True) as tmp:
        tmp.write_bytes(proto)
    return int(sp.vocab_size())

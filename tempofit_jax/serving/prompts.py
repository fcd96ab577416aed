"""Prompt encoders for the server: ``encode(prompt, state [Ds]) -> (tokens int32 [T], mask bool [T])``.

``from_tokenizer`` wraps ``models.tokenizer.PaligemmaTokenizer`` (openpi's prompt format; for
π0.5 the normalized robot state is written into the prompt as 256-bin text). It loads any
SentencePiece model: PaliGemma's ``paligemma_tokenizer.model`` for openpi checkpoints, or a policy
bundle's ``tokenizer.model``. Over-long prompts raise (never truncated).
"""

from __future__ import annotations

import os

import numpy as np

from tempofit_jax.serving.inputs import PromptEncoder


def from_tokenizer(tokenizer) -> PromptEncoder:
    """A single-prompt encoder over a ``PaligemmaTokenizer``."""

    def encode(prompt: str, state: np.ndarray):
        states = state[None].astype(np.float32) if tokenizer.discrete_state_input else None
        tokens, mask = tokenizer.tokenize([prompt], states)
        return tokens[0], mask[0]

    return encode


def load_encoder(model_path: str | os.PathLike, model_config) -> PromptEncoder:
    """Encoder for ``model_config`` from a SentencePiece file (vocabulary checked against the model)."""
    from tempofit_jax.models.tokenizer import PaligemmaTokenizer

    return from_tokenizer(PaligemmaTokenizer.from_config(model_path, model_config, truncate=False))

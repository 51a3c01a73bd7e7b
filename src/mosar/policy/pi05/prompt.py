"""pi0.5's language input: the state discretised into the prompt, and the tokenizer from a local file.

pi0.5 has no continuous state input. The (normalised) state is zero-padded to ``max_state_dim``,
cut into 256 equal bins on [-1, 1] and written into the prompt as
``"Task: {instruction}, State: {b_1 b_2 ...};\\nAction: "`` (openpi's ``PaligemmaTokenizer``, LeRobot's
``Pi05PrepareStateTokenizerProcessorStep``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TOKENIZER_FILE = "tokenizer.json"


def discretize_state(state: np.ndarray, bins: int = 256, max_state_dim: int | None = None) -> np.ndarray:
    """Bin indices in [0, bins) of a state ``(B, S)`` on [-1, 1] (values outside are clipped), after
    zero-padding to ``max_state_dim``: ``digitize(s, linspace(-1, 1, bins + 1)[:-1]) - 1``."""
    s = np.asarray(state, dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"state must be (B, S), got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("state contains a non-finite value")
    if max_state_dim is not None:
        if s.shape[1] > max_state_dim:
            raise ValueError(f"state has {s.shape[1]} dims, more than max_state_dim {max_state_dim}")
        s = np.pad(s, ((0, 0), (0, max_state_dim - s.shape[1])))
    edges = np.linspace(-1.0, 1.0, bins + 1)[:-1]
    return np.digitize(np.clip(s, -1.0, 1.0), edges) - 1


def format_prompt(instruction: str, state_bins: np.ndarray) -> str:
    """``"Task: {text}, State: {bins};\\nAction: "`` with the instruction cleaned as LeRobot does
    (stripped, underscores and newlines to spaces)."""
    text = instruction.strip().replace("_", " ").replace("\n", " ")
    if not text:
        raise ValueError("empty instruction")
    return f"Task: {text}, State: {' '.join(str(int(b)) for b in state_bins)};\nAction: "


def load_tokenizer(directory: str | Path):
    """A fast tokenizer from ``directory/tokenizer.json`` (e.g. a local copy of PaliGemma's); the
    error names the missing file. Nothing is downloaded."""
    from transformers import PreTrainedTokenizerFast

    d = Path(directory)
    f = d / TOKENIZER_FILE if d.is_dir() or not d.suffix else d
    if not f.is_file():
        raise FileNotFoundError(f"no tokenizer file at {str(f)!r} (pass --tokenizer DIR holding {TOKENIZER_FILE})")
    tok = PreTrainedTokenizerFast(tokenizer_file=str(f))
    if tok.pad_token is None:
        tok.pad_token = tok.convert_ids_to_tokens(0)
    tok.padding_side = "right"
    return tok


def build_tokenizer(texts: list[str], path: str | Path, vocab_size: int = 400) -> Path:
    """Train a small byte-level BPE on ``texts`` and save it as ``path/tokenizer.json`` (``<pad>`` = 0,
    a ``<bos>`` prepended like PaliGemma's). For tests and CPU checks of a random pi0.5, never a
    stand-in for PaliGemma's tokenizer with real weights."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=["<pad>", "<unk>", "<bos>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer)
    tok.post_processor = processors.TemplateProcessing(
        single="<bos> $A", special_tokens=[("<bos>", tok.token_to_id("<bos>"))]
    )
    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    tok.save(str(d / TOKENIZER_FILE))
    return d

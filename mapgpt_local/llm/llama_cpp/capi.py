"""The llama-cpp-python low-level API this package drives: the version gate, the
weights, the vocabulary, and hiding llama.cpp's logs.

A llama-cpp-python whose low-level API differs fails with one clear line, not a
crash in ctypes.
"""

from __future__ import annotations

import contextlib
import os
import weakref
from pathlib import Path

from ...errors import ModelError

TESTED_VERSIONS = ("0.3.36", "0.3.38")
TESTED_VERSION = TESTED_VERSIONS[-1]
REQUIREMENT = "llama-cpp-python>=0.3.36,<0.4"  # pyproject.toml's bound: the versions this gate accepts and were tested
NEEDED = ("llama_model_load_from_file", "llama_init_from_model", "llama_batch_init", "llama_decode",
          "llama_get_logits_ith", "llama_get_memory", "llama_memory_seq_rm", "llama_memory_seq_cp",
          "llama_memory_clear", "llama_vocab_is_eog", "llama_model_get_vocab", "llama_sampler_init_grammar",
          "llama_sampler_apply", "llama_sampler_accept")


def accepted(version: str) -> bool:
    """Within ``REQUIREMENT``: 0.3.36 up to, not including, 0.4."""
    parts = version.split(".")[:3]
    try:
        major, minor, patch = (int("".join(ch for ch in part if ch.isdigit()) or -1) for part in parts)
    except ValueError:
        return False
    return (major, minor) == (0, 3) and patch >= 36


def check_version(llama_cpp=None) -> None:
    """Refuse a llama-cpp-python whose low-level API this module does not know."""
    if llama_cpp is None:
        import llama_cpp  # noqa: F811
    version = getattr(llama_cpp, "__version__", "unknown")
    missing = [name for name in NEEDED if not hasattr(llama_cpp, name)]
    if not accepted(version) or missing or not hasattr(llama_cpp.llama_model_params, "use_extra_bufts"):
        raise ModelError(f"llama-cpp-python {version} is not supported: mapgpt-local drives its 0.3 low-level API "
                         f"(tested with {', '.join(TESTED_VERSIONS)})"
                         f"{'; it lacks ' + ', '.join(missing) if missing else ''}. "
                         f"pip install '{REQUIREMENT}'")


@contextlib.contextmanager
def quiet_stderr():
    """llama.cpp writes its logs to fd 2 directly; hide them."""
    fd = os.dup(2)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(fd, 2)
            os.close(fd)


class Vocabulary:
    """A model's vocabulary handle and size (what the matchers need)."""

    def __init__(self, vocab, n_vocab: int):
        self.vocab, self.n_vocab = vocab, n_vocab

    @classmethod
    def of(cls, llm) -> "Vocabulary":
        import llama_cpp

        return cls(llama_cpp.llama_model_get_vocab(llm.model), llm.n_vocab())


class Weights:
    """A GGUF model's weights, loaded once and shared by every context on them.

    ``repacked``: llama.cpp's CPU weight repacking (``use_extra_bufts``), faster
    prompt evaluation on some CPUs; but the repacked matrix kernels add up in
    another order for one row than for several, so a sequence's logits then
    depend on how many others share its batch, enough to change an answer. The
    plain layout gives the same bits for any batch
    of single tokens, so answers do not depend on ``--parallel``."""

    def __init__(self, path: Path, repacked: bool = False):
        import llama_cpp

        check_version(llama_cpp)
        llama_cpp.llama_backend_init()
        params = llama_cpp.llama_model_default_params()
        params.use_extra_bufts = repacked
        with quiet_stderr():
            self.model = llama_cpp.llama_model_load_from_file(str(path).encode(), params)
        if not self.model:
            raise ModelError(f"llama.cpp could not load {path} (a corrupt or unsupported GGUF?)")
        self.vocab = llama_cpp.llama_model_get_vocab(self.model)
        self.n_vocab = llama_cpp.llama_vocab_n_tokens(self.vocab)
        self.vocabulary = Vocabulary(self.vocab, self.n_vocab)
        weakref.finalize(self, llama_cpp.llama_model_free, self.model)

    def is_end(self, token: int) -> bool:
        import llama_cpp

        return bool(llama_cpp.llama_vocab_is_eog(self.vocab, token))

    def lora(self, path: Path):
        """A LoRA adapter GGUF for these weights (freed with the model)."""
        import llama_cpp

        if not Path(path).is_file():
            raise ModelError(f"LoRA adapter {path} does not exist")
        with quiet_stderr():
            adapter = llama_cpp.llama_adapter_lora_init(self.model, str(path).encode())
        if not adapter:
            raise ModelError(f"llama.cpp could not load the LoRA adapter {path} for this model "
                             "(another architecture, or tensors that do not fit it?)")
        return adapter


def set_lora(ctx, adapter, scale: float = 1.0) -> None:
    """Apply ``adapter`` to every sequence of context ``ctx``."""
    import ctypes

    import llama_cpp

    with quiet_stderr():
        if hasattr(llama_cpp, "llama_set_adapters_lora"):
            adapters = (llama_cpp.llama_adapter_lora_p_ctypes * 1)(adapter)
            scales = (ctypes.c_float * 1)(scale)
            failed = llama_cpp.llama_set_adapters_lora(ctx, adapters, 1, scales)
        else:  # the name before llama.cpp took several adapters at once
            failed = llama_cpp.llama_set_adapter_lora(ctx, adapter, scale)
    if failed:
        raise ModelError("llama.cpp refused to apply the LoRA adapter to the context")

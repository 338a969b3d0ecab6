"""Every use of llama-cpp-python below its public ``Llama`` API, in one place.

The text path loads the weights itself and decodes in its own context, which holds
one sequence per episode in flight (``SequenceContext``): each decoding step
evaluates the next token of every waiting sequence in one ``llama_decode``. By
default the weights are loaded without llama.cpp's CPU repacking
(``use_extra_bufts``): the repacked matrix kernels add up in another order for one
row than for several, so a sequence's logits would depend on how many others
share its batch (max |logit difference| 0.99 on Gemma 3 270M, 4 sequences). Plain
layouts give the same bits for any batch of single tokens, so answers do not
depend on ``--parallel`` (tests/test_parallel.py checks it). Prompts are still
evaluated in aligned chunks of one sequence each (``prefill``), as before.

Checked against the llama-cpp-python versions this was written for: a different
minor version fails with one clear line, not a crash in ctypes.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading
import time
import weakref
from pathlib import Path

import numpy as np

from ..errors import ModelError

TESTED_VERSION = "0.3.36"
NEEDED = ("llama_model_load_from_file", "llama_init_from_model", "llama_batch_init", "llama_decode",
          "llama_get_logits_ith", "llama_get_memory", "llama_memory_seq_rm", "llama_memory_seq_cp",
          "llama_memory_clear", "llama_vocab_is_eog", "llama_model_get_vocab", "llama_sampler_init_grammar",
          "llama_sampler_apply", "llama_sampler_accept")


def check_version(llama_cpp=None) -> None:
    """Refuse a llama-cpp-python whose low-level API this module does not know."""
    if llama_cpp is None:
        import llama_cpp
    version = getattr(llama_cpp, "__version__", "unknown")
    missing = [name for name in NEEDED if not hasattr(llama_cpp, name)]
    if not version.startswith("0.3.") or missing or not hasattr(llama_cpp.llama_model_params, "use_extra_bufts"):
        raise ModelError(f"llama-cpp-python {version} is not supported: mapgpt-local drives its 0.3 low-level API "
                         f"(tested with {TESTED_VERSION}){'; it lacks ' + ', '.join(missing) if missing else ''}. "
                         f"pip install 'llama-cpp-python=={TESTED_VERSION}'")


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

    ``repacked``: llama.cpp's CPU weight repacking, faster prompt evaluation on
    some CPUs, but a sequence's logits then depend on the batch it is in."""

    def __init__(self, path: Path, repacked: bool = False):
        import llama_cpp

        check_version(llama_cpp)
        llama_cpp.llama_backend_init()
        params = llama_cpp.llama_model_default_params()
        params.use_extra_bufts = repacked  # see the module's docstring
        with quiet_stderr():
            self.model = llama_cpp.llama_model_load_from_file(str(path).encode(), params)
        if not self.model:
            raise ModelError(f"llama.cpp could not load {path} (a corrupt or unsupported GGUF?)")
        self.vocab = llama_cpp.llama_model_get_vocab(self.model)
        self.n_vocab = llama_cpp.llama_vocab_n_tokens(self.vocab)
        weakref.finalize(self, llama_cpp.llama_model_free, self.model)

    def is_end(self, token: int) -> bool:
        import llama_cpp

        return bool(llama_cpp.llama_vocab_is_eog(self.vocab, token))


class SequenceContext:
    """One llama.cpp context with ``n_seq`` sequences of ``n_ctx`` positions each
    (one KV stream each, so a sequence's cells are laid out as in a context of its
    own). Threads drive one sequence each; ``Sequence.step`` from several threads
    is gathered into one batch: a caller waits until every sequence that is
    generating has its token in, or ``gather_seconds`` pass, and the last one in
    evaluates the batch for all.
    """

    def __init__(self, weights: Weights, n_seq: int, n_ctx: int, threads: int, n_batch: int = 64,
                 gather_seconds: float = 0.005):
        import llama_cpp

        self.weights, self.n_seq, self.n_ctx, self.gather_seconds = weights, n_seq, n_ctx, gather_seconds
        params = llama_cpp.llama_context_default_params()
        # a batch is a prompt chunk or one token a sequence; its size bounds the
        # compute buffer (n_batch rows of logits over the vocabulary)
        n_batch = max(n_batch, n_seq)
        params.n_ctx, params.n_batch, params.n_ubatch = n_ctx * n_seq, n_batch, n_batch
        params.n_seq_max, params.kv_unified = n_seq, False
        params.n_threads = params.n_threads_batch = threads
        params.flash_attn_type = llama_cpp.LLAMA_FLASH_ATTN_TYPE_DISABLED  # as llama-cpp-python's Llama has it
        with quiet_stderr():
            self.ctx = llama_cpp.llama_init_from_model(weights.model, params)
        if not self.ctx:
            raise ModelError(f"llama.cpp could not make a context of {n_seq} x {n_ctx} positions")
        self.memory = llama_cpp.llama_get_memory(self.ctx)
        self.n_batch = n_batch
        self._batch = llama_cpp.llama_batch_init(n_batch, 0, 1)
        weakref.finalize(self, _free_context, self.ctx, self._batch)
        self._cond = threading.Condition()
        self._busy = False
        self._generating = 0
        self._pending: dict[int, tuple[int, int]] = {}
        self._results: dict[int, object] = {}
        self.sequences = [Sequence(self, i) for i in range(n_seq)]
        # for the benchmark: generation batches so far, the sequences they held, the
        # largest; and the seconds spent inside llama_decode
        self.batches = self.batched = self.largest_batch = 0
        self.decode_seconds = 0.0

    # -- exclusive use of the context ---------------------------------------
    @contextlib.contextmanager
    def exclusive(self):
        with self._cond:
            while self._busy:
                self._cond.wait()
            self._busy = True
        try:
            yield
        finally:
            with self._cond:
                self._busy = False
                self._cond.notify_all()

    def _decode(self, items: list[tuple[int, list[int], int]]) -> list[np.ndarray]:
        """Evaluate ``tokens`` of each ``(seq, tokens, first position)``; the logits
        after each item's last token. The caller holds the context."""
        import llama_cpp

        batch = self._batch
        n = 0
        for seq, tokens, start in items:
            for i, token in enumerate(tokens):
                batch.token[n], batch.pos[n], batch.n_seq_id[n] = token, start + i, 1
                batch.seq_id[n][0], batch.logits[n] = seq, i == len(tokens) - 1
                n += 1
        batch.n_tokens = n
        started = time.perf_counter()
        status = llama_cpp.llama_decode(self.ctx, batch)
        self.decode_seconds += time.perf_counter() - started
        if status != 0:
            raise ModelError(f"llama.cpp could not evaluate a batch of {n} tokens (llama_decode: {status})")
        out, row = [], -1
        for _, tokens, _ in items:
            row += len(tokens)
            ptr = llama_cpp.llama_get_logits_ith(self.ctx, row)
            out.append(np.ctypeslib.as_array(ptr, shape=(self.weights.n_vocab,)).copy())
        return out

    # -- batched generation ----------------------------------------------------
    def _step(self, seq: int, token: int, position: int) -> np.ndarray:
        with self._cond:
            self._pending[seq] = (token, position)
            arrived = time.perf_counter()
            while seq not in self._results:
                full = len(self._pending) >= self._generating
                late = time.perf_counter() - arrived >= self.gather_seconds
                if not self._busy and self._pending and (full or late):
                    batch, self._pending = self._pending, {}
                    self._busy = True
                    self._cond.release()
                    try:
                        logits = self._decode([(s, [t], p) for s, (t, p) in batch.items()])
                        results = dict(zip(batch, logits))
                    except Exception as exc:  # every caller of this batch gets the error
                        results = {s: exc for s in batch}
                    finally:
                        self._cond.acquire()
                        self._busy = False
                    self.batches += 1
                    self.batched += len(batch)
                    self.largest_batch = max(self.largest_batch, len(batch))
                    self._results.update(results)
                    self._cond.notify_all()
                else:
                    self._cond.wait(timeout=self.gather_seconds)
            result = self._results.pop(seq)
        if isinstance(result, Exception):
            raise result
        return result

    def _generation(self, delta: int) -> None:
        with self._cond:
            self._generating += delta
            self._cond.notify_all()


def _free_context(ctx, batch) -> None:
    import llama_cpp

    llama_cpp.llama_batch_free(batch)
    llama_cpp.llama_free(ctx)


class Sequence:
    """One sequence of a ``SequenceContext``: the tokens its cells hold, and how many
    of them were evaluated as whole aligned prompt chunks (reusable as a prefix)."""

    def __init__(self, context: SequenceContext, seq_id: int):
        self.context, self.id = context, seq_id
        self.held: list[int] = []
        self.whole_chunks = 0
        self._logits: np.ndarray | None = None

    def others(self) -> list["Sequence"]:
        return [s for s in self.context.sequences if s is not self]

    def is_end(self, token: int) -> bool:
        return self.context.weights.is_end(token)

    def keep(self, n: int) -> None:
        """Drop the cells past the first ``n`` positions."""
        import llama_cpp

        with self.context.exclusive():
            if n == 0 or not llama_cpp.llama_memory_seq_rm(self.context.memory, self.id, n, -1):
                llama_cpp.llama_memory_seq_rm(self.context.memory, self.id, -1, -1)
                n = 0
            del self.held[n:]
            self.whole_chunks = min(self.whole_chunks, n)

    def adopt(self, reusable, better_than: int) -> int | None:
        """Take over the longest prefix another sequence holds, when it is longer than
        ``better_than``: ``reusable(held, whole_chunks)`` says how much of a sequence's
        cells may serve. llama.cpp copies the whole stream, and the rest is dropped.
        Returns the positions taken, or None. Choice and copy happen under the
        context's lock, so the source cannot change in between."""
        import llama_cpp

        with self.context.exclusive():
            best, source = better_than, None
            for other in self.others():
                n = reusable(other.held, other.whole_chunks)
                if n > best:
                    best, source = n, other
            if source is None:
                return None
            memory = self.context.memory
            llama_cpp.llama_memory_seq_rm(memory, self.id, -1, -1)
            llama_cpp.llama_memory_seq_cp(memory, source.id, self.id, -1, -1)
            llama_cpp.llama_memory_seq_rm(memory, self.id, best, -1)
            self.held, self.whole_chunks = source.held[:best], best
            return best

    def evaluate(self, tokens: list[int]) -> None:
        """Evaluate ``tokens`` next, in batches of this sequence alone (prompt chunks,
        forced tokens)."""
        if len(self.held) + len(tokens) > self.context.n_ctx:
            raise ModelError(f"{len(self.held) + len(tokens)} positions do not fit the context of {self.context.n_ctx}")
        size = self.context.n_batch
        for a in range(0, len(tokens), size):
            with self.context.exclusive():
                self._logits = self.context._decode([(self.id, tokens[a:a + size], len(self.held))])[0]
                self.held.extend(tokens[a:a + size])

    def step(self, token: int) -> None:
        """Evaluate one generated token, batched with the other generating sequences."""
        if len(self.held) + 1 > self.context.n_ctx:
            raise ModelError(f"the answer does not fit the context of {self.context.n_ctx}")
        self._logits = self.context._step(self.id, token, len(self.held))
        self.held.append(token)

    def logits(self) -> np.ndarray:
        return self._logits  # a fresh array from each evaluation, the caller's to change

    @contextlib.contextmanager
    def generating(self):
        """While the answer is generated: the batch waits for this sequence's tokens."""
        self.context._generation(+1)
        try:
            yield
        finally:
            self.context._generation(-1)


class GBNFMatcher:
    """llama.cpp's own GBNF grammar sampler as a ``decoding.matchers.TokenMatcher``."""

    def __init__(self, weights: Weights, grammar: str):
        import llama_cpp

        self._n = weights.n_vocab
        with quiet_stderr():
            self._sampler = llama_cpp.llama_sampler_init_grammar(weights.vocab, grammar.encode(), b"root")
        if not self._sampler:
            raise ModelError("llama.cpp could not parse the answer grammar")
        weakref.finalize(self, llama_cpp.llama_sampler_free, self._sampler)
        self._data = np.zeros(self._n, dtype=[("id", np.int32), ("logit", np.float32), ("p", np.float32)])
        self._data["id"] = np.arange(self._n)

    def _apply(self, data: np.ndarray) -> np.ndarray:
        import llama_cpp

        array = llama_cpp.llama_token_data_array(
            data=data.ctypes.data_as(ctypes.POINTER(llama_cpp.llama_token_data)), size=len(data), selected=-1,
            sorted=False)
        llama_cpp.llama_sampler_apply(self._sampler, ctypes.byref(array))
        return data["logit"]

    def forced_tokens(self) -> list[int]:
        return []

    def accepts(self, token: int) -> bool:
        one = np.zeros(1, dtype=self._data.dtype)
        one["id"], one["logit"] = token, 0.0
        return bool(np.isfinite(self._apply(one)[0]))

    def mask(self, logits: np.ndarray) -> None:
        self._data["logit"] = 0.0
        allowed = np.isfinite(self._apply(self._data))
        logits[: self._n][~allowed] = -np.inf
        logits[self._n:] = -np.inf

    def advance(self, tokens: list[int], text: str) -> None:
        import llama_cpp

        for token in tokens:
            llama_cpp.llama_sampler_accept(self._sampler, token)

    def done(self) -> bool:
        return False  # the grammar allows only the end token once the answer is complete


# -- images (the multimodal path keeps llama-cpp-python's Llama and its chat handler)
IMAGE_POSITION = -1  # what input_ids hold where an image was evaluated: never a token, so never a reusable prefix


def load_projector(handler, llm, projector: Path, model: Path) -> None:
    """Load the projector now rather than at the first image (the handler loads it
    lazily), so a mismatched or corrupt file fails before any episode runs."""
    init = getattr(handler, "_init_mtmd_context", None)
    if init is None:
        import llama_cpp

        raise ModelError(f"llama-cpp-python {llama_cpp.__version__} has vision handlers without libmtmd; "
                         f"the multimodal path needs one that has it ({TESTED_VERSION} is tested)")
    try:
        with quiet_stderr():
            init(llm)
    except ValueError as exc:
        raise ModelError(f"llama.cpp could not load the projector {projector} for {model}: {exc} "
                         "(is it this model's projector? its output size must equal the model's embedding size)") from None


def media_marker() -> str:
    import llama_cpp.mtmd_cpp as mtmd

    return mtmd.mtmd_default_marker().decode()


@contextlib.contextmanager
def mtmd_chunks(handler, text: str, paths: list[Path], add_special: bool = True):
    """``text`` (with one media marker per image) and the images, tokenized by the
    projector's mtmd context; yields the list of chunks, freed afterwards."""
    import llama_cpp.mtmd_cpp as mtmd

    bitmaps, chunks = [], mtmd.mtmd_input_chunks_init()
    try:
        for path in paths:
            data = Path(path).read_bytes()
            with quiet_stderr():
                bitmap = mtmd.mtmd_helper_bitmap_init_from_buf(
                    handler.mtmd_ctx, (ctypes.c_uint8 * len(data)).from_buffer(bytearray(data)), len(data), False)
            if bitmap is None:
                raise ModelError(f"llama.cpp could not decode the image {path}")
            bitmaps.append(bitmap)
        encoded = text.encode()
        inp = mtmd.mtmd_input_text()
        inp.text, inp.text_len, inp.add_special, inp.parse_special = encoded, len(encoded), add_special, True
        with quiet_stderr():
            status = mtmd.mtmd_tokenize(handler.mtmd_ctx, chunks, ctypes.byref(inp),
                                        (mtmd.mtmd_bitmap_p_ctypes * len(bitmaps))(*bitmaps), len(bitmaps))
        if status != 0:
            raise ModelError(f"llama.cpp could not tokenize the prompt with its {len(paths)} images (mtmd_tokenize: {status})")
        yield [mtmd.mtmd_input_chunks_get(chunks, i) for i in range(mtmd.mtmd_input_chunks_size(chunks))]
    finally:
        mtmd.mtmd_input_chunks_free(chunks)
        for bitmap in bitmaps:
            mtmd.mtmd_bitmap_free(bitmap)


def chunk_positions(chunk) -> int:
    import llama_cpp.mtmd_cpp as mtmd

    return int(mtmd.mtmd_input_chunk_get_n_tokens(chunk))


def chunk_text_tokens(chunk) -> list[int] | None:
    """A text chunk's tokens; None for an image chunk."""
    import llama_cpp.mtmd_cpp as mtmd

    if mtmd.mtmd_input_chunk_get_type(chunk) != mtmd.MTMD_INPUT_CHUNK_TYPE_TEXT:
        return None
    n = ctypes.c_size_t()
    ptr = mtmd.mtmd_input_chunk_get_tokens_text(chunk, ctypes.byref(n))
    return [ptr[i] for i in range(n.value)]


class LlamaObjectSequence:
    """The one sequence of a ``Llama`` object's own context, with the interface of
    ``Sequence`` (the multimodal path, whose chat handler needs the Llama object)."""

    def __init__(self, llm):
        check_version()
        self.llm = llm
        self.whole_chunks = 0

    @property
    def held(self) -> list[int]:
        return self.llm.input_ids[: self.llm.n_tokens].tolist()

    def keep(self, n: int) -> None:
        import llama_cpp

        memory = llama_cpp.llama_get_memory(self.llm.ctx)
        if n == 0 or not llama_cpp.llama_memory_seq_rm(memory, 0, n, -1):
            llama_cpp.llama_memory_clear(memory, True)
            n = 0
        self.llm.n_tokens = n
        self.whole_chunks = min(self.whole_chunks, n)

    def adopt(self, reusable, better_than: int) -> None:
        return None  # no other sequence

    def evaluate(self, tokens: list[int]) -> None:
        self.llm.eval(tokens)

    def step(self, token: int) -> None:
        self.llm.eval([token])

    def logits(self) -> np.ndarray:
        import llama_cpp

        ptr = llama_cpp.llama_get_logits(self.llm.ctx)
        return np.ctypeslib.as_array(ptr, shape=(self.llm.n_vocab(),)).copy()

    @contextlib.contextmanager
    def generating(self):
        yield

    def evaluate_image(self, handler, chunk) -> None:
        """Evaluate an image chunk next through mtmd."""
        import llama_cpp
        import llama_cpp.mtmd_cpp as mtmd

        llm = self.llm
        start, end = llm.n_tokens, llama_cpp.llama_pos(0)
        with quiet_stderr():
            status = mtmd.mtmd_helper_eval_chunk_single(handler.mtmd_ctx, llm.ctx, chunk, start, 0, llm.n_batch,
                                                        False, ctypes.byref(end))
        if status != 0:
            raise ModelError(f"llama.cpp could not evaluate an image of the prompt (mtmd: {status})")
        llm.input_ids[start:end.value] = IMAGE_POSITION
        llm.n_tokens = end.value

    def is_end(self, token: int) -> bool:
        import llama_cpp

        return bool(llama_cpp.llama_vocab_is_eog(llama_cpp.llama_model_get_vocab(self.llm.model), token))

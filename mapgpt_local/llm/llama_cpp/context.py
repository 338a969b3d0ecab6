"""One llama.cpp context holding one sequence per episode in flight.

Every ``llama_decode`` holds the tokens of one sequence only: a prompt chunk, a
forced token or a generated one, exactly the batches a run of one episode at a
time evaluates. Several sequences' next tokens in one decode are not exact: with a
LoRA adapter even two of them give some sequence other logits than alone (by up
to about 2), and from 8 rows on llama.cpp's K-quant products take other kernels,
adapter or not (``eval/bench_batch_cost.py`` measures both), so an episode's
answers would depend on what else was in flight. What that exactness costs in
speed is in ``docs/design.md``.
"""

from __future__ import annotations

import contextlib
import threading
import time
import weakref
from typing import Callable

import numpy as np

from ...errors import ModelError
from .capi import Weights, quiet_stderr, set_lora


class SequenceContext:
    """One llama.cpp context with ``n_seq`` sequences of ``n_ctx`` positions each
    (one KV stream each, so a sequence's cells are laid out as in a context of its
    own). Threads drive one sequence each and take turns at the context: each
    evaluation is of one sequence's tokens.
    """

    def __init__(self, weights: Weights, n_seq: int, n_ctx: int, threads: int, n_batch: int = 64, lora=None):
        import llama_cpp

        self.weights, self.n_seq, self.n_ctx = weights, n_seq, n_ctx
        params = llama_cpp.llama_context_default_params()
        # a batch is a prompt chunk or a sequence's next token(s); its size bounds
        # the compute buffer (n_batch rows of logits over the vocabulary)
        params.n_ctx, params.n_batch, params.n_ubatch = n_ctx * n_seq, n_batch, n_batch
        params.n_seq_max, params.kv_unified = n_seq, False
        params.n_threads = params.n_threads_batch = threads
        params.flash_attn_type = llama_cpp.LLAMA_FLASH_ATTN_TYPE_DISABLED  # as llama-cpp-python's Llama has it
        with quiet_stderr():
            self.ctx = llama_cpp.llama_init_from_model(weights.model, params)
        if not self.ctx:
            raise ModelError(f"llama.cpp could not make a context of {n_seq} x {n_ctx} positions")
        if lora is not None:
            set_lora(self.ctx, lora)
        self.memory = llama_cpp.llama_get_memory(self.ctx)
        self.n_batch = n_batch
        self._batch = llama_cpp.llama_batch_init(n_batch, 0, 1)
        weakref.finalize(self, _free_context, self.ctx, self._batch)
        self._cond = threading.Condition()
        self._busy = False
        self.sequences = [Sequence(self, i) for i in range(n_seq)]
        self.decode_seconds = 0.0  # inside llama_decode, for the benchmark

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

    def decode(self, seq: int, tokens: list[int], start: int) -> np.ndarray:
        """Evaluate ``tokens`` of sequence ``seq`` from position ``start``; the logits
        after the last of them. The caller holds the context."""
        import llama_cpp

        batch = self._batch
        for i, token in enumerate(tokens):
            batch.token[i], batch.pos[i], batch.n_seq_id[i] = token, start + i, 1
            batch.seq_id[i][0], batch.logits[i] = seq, i == len(tokens) - 1
        batch.n_tokens = len(tokens)
        started = time.perf_counter()
        status = llama_cpp.llama_decode(self.ctx, batch)
        self.decode_seconds += time.perf_counter() - started
        if status != 0:
            raise ModelError(f"llama.cpp could not evaluate a batch of {len(tokens)} tokens (llama_decode: {status})")
        ptr = llama_cpp.llama_get_logits_ith(self.ctx, len(tokens) - 1)
        return np.ctypeslib.as_array(ptr, shape=(self.weights.n_vocab,)).copy()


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

    def adopt(self, reusable: Callable[[list[int], int], int], better_than: int) -> int | None:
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
                self._logits = self.context.decode(self.id, tokens[a:a + size], len(self.held))
                self.held.extend(tokens[a:a + size])

    def step(self, token: int) -> None:
        """Evaluate one generated token (alone in its batch, as one episode at a time does)."""
        if len(self.held) + 1 > self.context.n_ctx:
            raise ModelError(f"the answer does not fit the context of {self.context.n_ctx}")
        with self.context.exclusive():
            self._logits = self.context.decode(self.id, [token], len(self.held))
        self.held.append(token)

    def logits(self) -> np.ndarray:
        return self._logits  # a fresh array from each evaluation, the caller's to change

    def generating(self):
        return contextlib.nullcontext()  # nothing waits on a sequence's tokens

    def savepoint(self) -> None:
        pass  # keep() cuts a llama.cpp cache back anywhere

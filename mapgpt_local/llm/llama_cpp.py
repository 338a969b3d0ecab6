"""llama-cpp-python backend: GGUF models, llguidance or GBNF constraints, KV prefix reuse."""

from __future__ import annotations

import contextlib
import os
import time
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..decoding.constraint import render_gbnf, render_lark
from ..errors import ModelError
from .base import Completion, CompletionRequest
from .layout import completion_text, messages
from .registry import ModelSpec
from .sampling import (
    answer_finished,
    apply_bitmask,
    at_action_slot,
    option_probabilities,
    reusable_prefix,
    sample_token,
)


@contextlib.contextmanager
def _quiet_stderr():
    """llama.cpp writes its load log to fd 2 directly; hide it unless loading fails."""
    fd = os.dup(2)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(fd, 2)
            os.close(fd)


def check_gguf(path: Path) -> None:
    if not path.is_file():
        raise ModelError(f"model file {path} does not exist")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"GGUF":
        raise ModelError(f"{path} is not a GGUF file (starts with {magic!r}); is it corrupt or a different format?")


VISION_HANDLERS = {
    "llava-1-5": "Llava15ChatHandler",
    "llava-1-6": "Llava16ChatHandler",
    "moondream": "MoondreamChatHandler",
    "nanollava": "NanoLlavaChatHandler",
    "llama-3-vision-alpha": "Llama3VisionAlphaChatHandler",
    "minicpm-v-2.6": "MiniCPMv26ChatHandler",
    "qwen2.5-vl": "Qwen25VLChatHandler",
}


def vision_chat_handler(chat_format: str, projector: Path):
    """llama-cpp-python's chat handler for a multimodal GGUF, by the registry's chat_format."""
    from llama_cpp import llama_chat_format

    name = VISION_HANDLERS.get(chat_format)
    if name is None:
        raise ModelError(f"chat_format {chat_format!r} names no vision chat handler; one of: {', '.join(VISION_HANDLERS)}")
    with _quiet_stderr():
        return getattr(llama_chat_format, name)(clip_model_path=str(projector), verbose=False)


def _load_projector(handler, llm, projector: Path, model: Path) -> None:
    """Load the projector now rather than at the first image (the handler loads it
    lazily), so a mismatched or corrupt file fails before any episode runs."""
    init = getattr(handler, "_init_mtmd_context", None)
    if init is None:
        import llama_cpp

        raise ModelError(f"llama-cpp-python {llama_cpp.__version__} has vision handlers without libmtmd; "
                         "the multimodal path needs one that has it (0.3.36 is tested)")
    try:
        with _quiet_stderr():
            init(llm)
    except ValueError as exc:
        raise ModelError(f"llama.cpp could not load the projector {projector} for {model}: {exc} "
                         "(is it this model's projector? its output size must equal the model's embedding size)") from None


def _image_positions(handler, path: Path) -> int:
    """Prompt positions the projector gives one image: tokenized (not encoded) by
    the handler's mtmd context, wrapper tokens of models that use them included."""
    import ctypes

    import llama_cpp.mtmd_cpp as mtmd

    data = path.read_bytes()
    with _quiet_stderr():
        bitmap = mtmd.mtmd_helper_bitmap_init_from_buf(
            handler.mtmd_ctx, (ctypes.c_uint8 * len(data)).from_buffer(bytearray(data)), len(data), False)
    if bitmap is None:
        raise ModelError(f"llama.cpp could not decode the image {path}")
    chunks = mtmd.mtmd_input_chunks_init()
    try:
        marker = mtmd.mtmd_default_marker()
        text = mtmd.mtmd_input_text()
        text.text, text.text_len, text.add_special, text.parse_special = marker, len(marker), False, True
        with _quiet_stderr():
            status = mtmd.mtmd_tokenize(handler.mtmd_ctx, chunks, ctypes.byref(text),
                                        (mtmd.mtmd_bitmap_p_ctypes * 1)(bitmap), 1)
        if status != 0:
            raise ModelError(f"llama.cpp could not tokenize the image {path} (mtmd_tokenize returned {status})")
        return int(mtmd.mtmd_helper_get_n_tokens(chunks))
    finally:
        mtmd.mtmd_input_chunks_free(chunks)
        mtmd.mtmd_bitmap_free(bitmap)


class _GuidedLogits:
    """A llama-cpp-python logits processor for a sampling loop we do not own (the
    vision chat handler's): it follows the generated tokens, records the option
    letters' probabilities at ``Action:`` from the raw logits, and masks the logits
    with an llguidance matcher. (Sampling here ourselves, to compute the mask only
    on rejection as ``_decode`` does, measured no faster: 32.0 vs 31.7 tokens/s on
    Gemma 3 270M, against 36.5 unconstrained.)"""

    def __init__(self, llm, matcher, letters: dict[str, int]):
        self.llm, self.matcher, self.letters = llm, matcher, letters
        self.prompt_length: int | None = None
        self.generated: list[int] = []
        self.text = b""
        self.scores: dict[str, float] | None = None

    def __call__(self, input_ids: np.ndarray, logits: np.ndarray) -> np.ndarray:
        if self.prompt_length is None:
            self.prompt_length = len(input_ids)
        new = [int(t) for t in input_ids[self.prompt_length + len(self.generated):]]
        if new:
            if self.matcher is not None and not self.matcher.consume_tokens(new):
                raise ModelError(f"llguidance refused the sampled tokens {new}: {self.matcher.get_error()}")
            self.generated += new
            self.text += self.llm.detokenize(new)
        logits = np.array(logits, dtype=np.float32)
        if self.letters and self.scores is None and at_action_slot(self.text.decode(errors="ignore")):
            self.scores = option_probabilities(logits, self.letters)
        if self.matcher is not None:
            apply_bitmask(logits, self.matcher.compute_bitmask())
        return logits


@dataclass
class LlamaCppBackend:
    """One loaded GGUF model.

    The prompt's longest common prefix with what the context already holds is
    not evaluated again (the task description is shared by every step), and the
    count of those tokens is reported as ``cached_tokens``.
    ``grammar_engine`` is ``llguidance`` (token masks computed by llguidance in
    our own sampling loop) or ``gbnf`` (llama.cpp's built-in grammar sampler).
    """

    llm: object
    model: str
    context_size: int
    grammar_engine: str = "llguidance"
    grammar_dir: Path | None = None
    action_scores: bool = False
    chat_format: str = "auto"
    seed: int = 0
    multimodal: bool = False
    name: str = "llama-cpp"
    _lltokenizer: object = field(default=None, init=False, repr=False)
    _letter_tokens: dict = field(default_factory=dict, init=False, repr=False)
    _image_tokens: dict = field(default_factory=dict, init=False, repr=False)

    @classmethod
    def from_spec(cls, spec: ModelSpec, *, n_ctx=None, threads=None, seed=0, grammar_engine="llguidance",
                  grammar_dir=None, action_scores=False, mmproj=None) -> "LlamaCppBackend":
        try:
            from llama_cpp import Llama
        except ImportError:
            raise ModelError("llama-cpp-python is not installed: pip install -e '.[llama]'") from None
        path = spec.locate()
        check_gguf(path)
        projector = Path(mmproj) if mmproj else spec.mmproj()
        handler = None
        if projector is not None:
            check_gguf(projector)
            handler = vision_chat_handler(spec.chat_format, projector)
        n_ctx = n_ctx or spec.context_size
        try:
            with _quiet_stderr():
                llm = Llama(model_path=str(path), n_ctx=n_ctx, n_threads=threads or os.cpu_count(), seed=seed,
                            verbose=False, chat_handler=handler)
        except ValueError as exc:
            raise ModelError(f"llama.cpp could not load {path}: {exc} (a corrupt or unsupported GGUF?)") from None
        backend = cls(llm, spec.name, n_ctx, grammar_engine, grammar_dir, action_scores, spec.chat_format, seed,
                      multimodal=handler is not None)
        if handler is not None:
            _load_projector(handler, llm, projector, path)
            # Free the projector while Python can still run the handler's cleanup;
            # left to interpreter shutdown it fails writing to a closed stdout.
            weakref.finalize(backend, llm.close)
        return backend

    # -- text and tokens --------------------------------------------------
    def prompt_text(self, system: str, user: str) -> str:
        template = self.llm.metadata.get("tokenizer.chat_template") if self.chat_format == "auto" else None
        if template:
            from llama_cpp.llama_chat_format import Jinja2ChatFormatter

            eos = self.llm.detokenize([self.llm.token_eos()]).decode(errors="ignore")
            bos = self.llm.detokenize([self.llm.token_bos()]).decode(errors="ignore")
            formatter = Jinja2ChatFormatter(template=template, eos_token=eos, bos_token=bos)
            return formatter(messages=messages(system, user)).prompt
        return completion_text(system, user)

    def tokenize(self, text: str) -> list[int]:
        """Prompt tokens, with one BOS (a chat template may already write it)."""
        bos = self.llm.detokenize([self.llm.token_bos()], special=True).decode(errors="ignore")
        return self.llm.tokenize(text.encode(), add_bos=not (bos and text.startswith(bos)), special=True)

    def count_tokens(self, text: str) -> int:
        return len(self.llm.tokenize(text.encode(), add_bos=False, special=True))

    def count_image_tokens(self, images) -> int:
        if not images:
            return 0
        if not self.multimodal:
            raise ModelError(f"model {self.model} takes no images: give its projector (--mmproj) or use --system two-stage")
        for _, path in images:
            if str(path) not in self._image_tokens:
                self._image_tokens[str(path)] = _image_positions(self.llm.chat_handler, Path(path))
        return sum(self._image_tokens[str(path)] for _, path in images)

    def _logits(self) -> np.ndarray:
        import llama_cpp

        ptr = llama_cpp.llama_get_logits(self.llm.ctx)
        return np.ctypeslib.as_array(ptr, shape=(self.llm.n_vocab(),)).copy()

    def _letter_token_ids(self, labels) -> dict[str, int]:
        out = {}
        for label in labels:
            if label not in self._letter_tokens:
                ids = self.llm.tokenize(label.encode(), add_bos=False, special=False)
                self._letter_tokens[label] = ids[0]
            out[label] = self._letter_tokens[label]
        return out

    def reset_cache(self) -> None:
        """Forget the evaluated prompt: the next one is evaluated from scratch."""
        self.llm.n_tokens = 0

    def _matcher(self, request: CompletionRequest):
        return self.compile_constraint(request.constraint)

    def compile_constraint(self, constraint):
        """An llguidance matcher for this answer shape and option set (cheap: the
        token masks are computed lazily while decoding)."""
        import llama_cpp
        import llguidance
        import llguidance.llamacpp

        if self._lltokenizer is None:
            vocab = llama_cpp.llama_model_get_vocab(self.llm.model)
            with warnings.catch_warnings():  # it calls a deprecated alias once per vocabulary entry
                warnings.simplefilter("ignore", DeprecationWarning)
                self._lltokenizer = llguidance.llamacpp.lltokenizer_from_vocab(vocab)
        matcher = llguidance.LLMatcher(self._lltokenizer, render_lark(constraint, self.grammar_dir))
        if matcher.is_error():
            raise ModelError(f"llguidance rejected the answer grammar: {matcher.get_error()}")
        return matcher

    # -- generation --------------------------------------------------------
    def _prefill(self, tokens: list[int]) -> int:
        """Evaluate ``tokens``, reusing the context's common prefix; returns its length."""
        import llama_cpp

        llm = self.llm
        prefix = reusable_prefix(llm.input_ids[: llm.n_tokens].tolist(), tokens, self.context_size)
        memory = llama_cpp.llama_get_memory(llm.ctx)
        if prefix and not llama_cpp.llama_memory_seq_rm(memory, 0, prefix, -1):
            prefix = 0  # this context cannot drop a suffix: start over
        if prefix == 0:
            llama_cpp.llama_memory_clear(memory, True)
        llm.n_tokens = prefix
        llm.eval(tokens[prefix:])
        return prefix

    def complete(self, request: CompletionRequest) -> Completion:
        if request.images:
            if not self.multimodal:
                raise ModelError(f"model {self.model} takes no images: give its projector (--mmproj) or use --system two-stage")
            return self._complete_vision(request)
        started = time.perf_counter()
        tokens = self.tokenize(self.prompt_text(request.system, request.user))
        cached = self._prefill(tokens)
        prefill = time.perf_counter() - started
        if request.constraint is not None and self.grammar_engine == "gbnf":
            return self._complete_gbnf(request, tokens, started, cached, prefill)
        matcher = self._matcher(request) if request.constraint is not None else None
        budget = request.token_budget(len(tokens), self.context_size)
        out, scores, stop_reason = self._decode(matcher, request.option_labels, budget, request.temperature,
                                                np.random.default_rng(request.seed))
        text = self.llm.detokenize(out).decode(errors="ignore")
        return Completion(text, len(tokens), len(out), time.perf_counter() - started, cached, scores, stop_reason, prefill)

    def _decode(self, matcher, labels, budget: int, temperature: float, rng) -> tuple[list[int], dict | None, str]:
        """The sampling loop, after the prompt is evaluated.

        Under a grammar: tokens the grammar forces are taken without sampling and
        evaluated in one batch; otherwise the token is sampled from the raw logits
        and the full token mask is computed only if the grammar rejects it. Both are
        exact: accepting an allowed draw from p is a draw from p restricted to the
        allowed set (rejection sampling), and the masked redraw covers the rest.
        """
        import llama_cpp

        vocab = llama_cpp.llama_model_get_vocab(self.llm.model)
        out: list[int] = []
        text = b""
        scores = None
        while len(out) < budget:
            logits = None
            if self.action_scores and scores is None and labels and at_action_slot(text.decode(errors="ignore")):
                logits = self._logits()
                scores = option_probabilities(logits, self._letter_token_ids(labels))
            forced = matcher.compute_ff_tokens() if matcher is not None else []
            if forced:
                forced = forced[: budget - len(out)]
                if not matcher.consume_tokens(forced):
                    raise ModelError(f"llguidance refused its own forced tokens: {matcher.get_error()}")
                new = forced
            else:
                logits = self._logits() if logits is None else logits
                token = sample_token(logits, temperature, rng)
                if matcher is not None and matcher.validate_tokens([token]) == 0:
                    apply_bitmask(logits, matcher.compute_bitmask())
                    token = sample_token(logits, temperature, rng)
                if matcher is not None and not matcher.consume_token(token):
                    raise ModelError(f"llguidance refused token {token}: {matcher.get_error()}")
                if llama_cpp.llama_vocab_is_eog(vocab, token):
                    return out, scores, "stop"
                new = [token]
            out.extend(new)
            text += self.llm.detokenize(new)
            if matcher is not None and matcher.is_stopped():
                return out, scores, "stop"
            if matcher is None and answer_finished(text.decode(errors="ignore")):
                return out, scores, "stop"
            self.llm.eval(new)
        return out, scores, "length"

    def _complete_vision(self, request: CompletionRequest) -> Completion:
        """Images through llama-cpp-python's vision chat handler, which owns the
        sampling loop: the constraint and the action scores ride along as a logits
        processor (llguidance), or the constraint goes to llama.cpp's GBNF sampler."""
        import base64

        from llama_cpp import LlamaGrammar

        started = time.perf_counter()
        # Images first, then the text that names them in order: the Llava-family
        # handlers render every image before any text whatever the content order.
        content = [{"type": "image_url", "image_url": {"url": "data:image/jpeg;base64,"
                                                        + base64.b64encode(Path(path).read_bytes()).decode()}}
                   for _, path in request.images]
        content.append({"type": "text", "text": request.user})
        grammar = None
        matcher = None
        if request.constraint is not None:
            if self.grammar_engine == "gbnf":
                grammar = LlamaGrammar.from_string(render_gbnf(request.constraint, self.grammar_dir), verbose=False)
            else:
                matcher = self.compile_constraint(request.constraint)
        letters = self._letter_token_ids(request.option_labels) if self.action_scores and request.option_labels else {}
        guide = _GuidedLogits(self.llm, matcher, letters) if matcher is not None or letters else None
        with _quiet_stderr():  # mtmd logs every image it encodes
            try:
                result = self.llm.create_chat_completion(
                    messages=[{"role": "system", "content": request.system}, {"role": "user", "content": content}],
                    grammar=grammar, logits_processor=[guide] if guide else None, max_tokens=request.token_budget(),
                    temperature=request.temperature, seed=request.seed, top_k=0, top_p=1.0, min_p=0.0,
                    repeat_penalty=1.0,
                )
            except ValueError as exc:  # the handler's errors: prompt past n_ctx, undecodable image, ...
                raise ModelError(f"{self.model} (multimodal): {exc}") from None
        choice, usage = result["choices"][0], result["usage"]
        return Completion(choice["message"]["content"] or "", usage["prompt_tokens"], usage["completion_tokens"],
                          time.perf_counter() - started, 0, guide.scores if guide else None,
                          "stop" if choice["finish_reason"] == "stop" else "length")

    def _complete_gbnf(self, request: CompletionRequest, tokens: list[int], started: float, cached: int,
                       prefill: float) -> Completion:
        """llama.cpp's own grammar sampler; the prompt is already evaluated, so
        create_completion finds it cached and re-evaluates only its last token."""
        from llama_cpp import LlamaGrammar

        grammar = LlamaGrammar.from_string(render_gbnf(request.constraint, self.grammar_dir), verbose=False)
        result = self.llm.create_completion(
            tokens, max_tokens=request.token_budget(len(tokens), self.context_size), temperature=request.temperature, top_k=0, top_p=1.0, min_p=0.0,
            seed=request.seed, grammar=grammar, repeat_penalty=1.0,
        )
        choice = result["choices"][0]
        usage = result["usage"]
        return Completion(choice["text"], usage["prompt_tokens"], usage["completion_tokens"],
                          time.perf_counter() - started, cached, None,
                          "stop" if choice["finish_reason"] == "stop" else "length", prefill)

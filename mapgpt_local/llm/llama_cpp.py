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

from ..decoding.constraint import render_checked_gbnf, render_lark
from ..errors import ModelError
from .base import Completion, CompletionRequest
from .layout import completion_text, messages
from .registry import ModelSpec
from .sampling import (
    PREFILL_CHUNK,
    aligned_batches,
    aligned_reuse,
    answer_finished,
    apply_bitmask,
    at_action_slot,
    common_prefix,
    option_probabilities,
    reusable_prefix,
    sample_token,
    single_option_scores,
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
    if path.is_dir():
        raise ModelError(f"{path} is a folder: the llama-cpp backend takes a .gguf file "
                         "(a Hugging Face model folder goes with --backend transformers)")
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


IMAGE_POSITION = -1  # what input_ids hold where an image was evaluated: never a token, so never a reusable prefix


def handler_prompt(handler, system: str, user: str, n_images: int) -> str:
    """The vision chat handler's own prompt text for the images (first, in order)
    and the step text, with the projector's media marker where each image goes."""
    import llama_cpp.mtmd_cpp as mtmd
    from jinja2.sandbox import ImmutableSandboxedEnvironment

    urls = [f"mapgpt-image-{i}" for i in range(n_images)]
    content = [{"type": "image_url", "image_url": {"url": url}} for url in urls] + [{"type": "text", "text": user}]
    template = ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True).from_string(handler.CHAT_FORMAT)
    # a dict, because some handlers' templates name the handler as `self`, which render() takes as itself
    text = template.render({"messages": [{"role": "system", "content": system}, {"role": "user", "content": content}],
                            "add_generation_prompt": True, "eos_token": "", "bos_token": "", "self": handler})
    marker = mtmd.mtmd_default_marker().decode()
    for url in urls:
        text = text.replace(url, marker)
    return text


@contextlib.contextmanager
def _mtmd_chunks(handler, text: str, paths: list[Path], add_special: bool = True):
    """``text`` (with one media marker per image) and the images, tokenized by the
    projector's mtmd context; yields the list of chunks, freed afterwards."""
    import ctypes

    import llama_cpp.mtmd_cpp as mtmd

    bitmaps, chunks = [], mtmd.mtmd_input_chunks_init()
    try:
        for path in paths:
            data = Path(path).read_bytes()
            with _quiet_stderr():
                bitmap = mtmd.mtmd_helper_bitmap_init_from_buf(
                    handler.mtmd_ctx, (ctypes.c_uint8 * len(data)).from_buffer(bytearray(data)), len(data), False)
            if bitmap is None:
                raise ModelError(f"llama.cpp could not decode the image {path}")
            bitmaps.append(bitmap)
        encoded = text.encode()
        inp = mtmd.mtmd_input_text()
        inp.text, inp.text_len, inp.add_special, inp.parse_special = encoded, len(encoded), add_special, True
        with _quiet_stderr():
            status = mtmd.mtmd_tokenize(handler.mtmd_ctx, chunks, ctypes.byref(inp),
                                        (mtmd.mtmd_bitmap_p_ctypes * len(bitmaps))(*bitmaps), len(bitmaps))
        if status != 0:
            raise ModelError(f"llama.cpp could not tokenize the prompt with its {len(paths)} images (mtmd_tokenize: {status})")
        yield [mtmd.mtmd_input_chunks_get(chunks, i) for i in range(mtmd.mtmd_input_chunks_size(chunks))]
    finally:
        mtmd.mtmd_input_chunks_free(chunks)
        for bitmap in bitmaps:
            mtmd.mtmd_bitmap_free(bitmap)


def _chunk_text_tokens(chunk) -> list[int] | None:
    """A text chunk's tokens; None for an image chunk."""
    import ctypes

    import llama_cpp.mtmd_cpp as mtmd

    if mtmd.mtmd_input_chunk_get_type(chunk) != mtmd.MTMD_INPUT_CHUNK_TYPE_TEXT:
        return None
    n = ctypes.c_size_t()
    ptr = mtmd.mtmd_input_chunk_get_tokens_text(chunk, ctypes.byref(n))
    return [ptr[i] for i in range(n.value)]


class _ScoreRecorder:
    """A llama-cpp-python logits processor that only watches: at ``Action:`` it
    records the option letters' probabilities from the raw logits (it runs before
    llama.cpp's grammar sampler) and passes the logits on unchanged."""

    def __init__(self, llm, prompt_length: int, letters: dict[str, int]):
        self.llm, self.prompt_length, self.letters = llm, prompt_length, letters
        self.scores: dict[str, float] | None = single_option_scores(list(letters))

    def __call__(self, input_ids: np.ndarray, logits: np.ndarray) -> np.ndarray:
        if self.scores is None and self.letters:
            text = self.llm.detokenize([int(t) for t in input_ids[self.prompt_length:]]).decode(errors="ignore")
            if at_action_slot(text):
                self.scores = option_probabilities(np.asarray(logits), self.letters)
        return logits


@dataclass
class LlamaCppBackend:
    """One loaded GGUF model.

    The prompt's longest common prefix with what the context already holds is
    not evaluated again (the task description is shared by every step), and the
    count of those tokens is reported as ``cached_tokens``. With a projector, the
    vision chat handler supplies the chat template and the mtmd context; images are
    evaluated through mtmd and the answer sampled by the same loop.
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
    prefill_chunk: int | None = PREFILL_CHUNK  # None: reuse any prefix (answers then depend on the cache)
    _whole_chunks: int = field(default=0, init=False, repr=False)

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
        if handler is None:
            backend.prompt_text("system", "user")  # a broken chat template fails here, not in the first episode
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
            try:
                formatter = Jinja2ChatFormatter(template=template, eos_token=eos, bos_token=bos)
                return formatter(messages=messages(system, user)).prompt
            except Exception as exc:  # jinja2's TemplateError, or whatever the template raises
                raise ModelError(f"the chat template of {self.model} (tokenizer.chat_template in the GGUF) "
                                 f"failed: {type(exc).__name__}: {exc}; pass --chat-format to use another") from None
        return completion_text(system, user)

    def tokenize(self, text: str) -> list[int]:
        """Prompt tokens, with one BOS (a chat template may already write it)."""
        bos = self.llm.detokenize([self.llm.token_bos()], special=True).decode(errors="ignore")
        return self.llm.tokenize(text.encode(), add_bos=not (bos and text.startswith(bos)), special=True)

    def count_tokens(self, text: str) -> int:
        return len(self.llm.tokenize(text.encode(), add_bos=False, special=True))

    def _require_images(self) -> None:
        if not self.multimodal:
            raise ModelError(f"model {self.model} takes no images: give its projector (--mmproj) or use --system two-stage")

    def count_image_tokens(self, images) -> int:
        if not images:
            return 0
        self._require_images()
        for _, path in images:
            if str(path) not in self._image_tokens:
                self._image_tokens[str(path)] = self._image_positions(Path(path))
        return sum(self._image_tokens[str(path)] for _, path in images)

    def _image_positions(self, path: Path) -> int:
        """Prompt positions the projector gives one image, wrapper tokens of models
        that use them included (tokenized by mtmd, not encoded)."""
        import llama_cpp.mtmd_cpp as mtmd

        handler = self.llm.chat_handler
        with _mtmd_chunks(handler, mtmd.mtmd_default_marker().decode(), [path], add_special=False) as chunks:
            return sum(int(mtmd.mtmd_input_chunk_get_n_tokens(c)) for c in chunks)

    def _logits(self) -> np.ndarray:
        import llama_cpp

        ptr = llama_cpp.llama_get_logits(self.llm.ctx)
        return np.ctypeslib.as_array(ptr, shape=(self.llm.n_vocab(),)).copy()

    def _letter_token_ids(self, labels) -> dict[str, int]:
        """The token that is exactly each letter: what follows ``Action: `` (the
        space is already written). Tokenizing the bare letter is not enough for
        SentencePiece vocabularies that add a space prefix ("A" -> "▁A" or
        "▁", "A"); those are looked up in the vocabulary."""
        out = {}
        for label in labels:
            if label not in self._letter_tokens:
                ids = self.llm.tokenize(label.encode(), add_bos=False, special=False)
                if len(ids) == 1 and self.llm.detokenize(ids) == label.encode():
                    self._letter_tokens[label] = ids[0]
                else:
                    self._letter_tokens.update(self._single_letter_tokens())
                if label not in self._letter_tokens:
                    raise ModelError(f"{self.model} has no token for the option letter {label!r}: action scores need one")
            out[label] = self._letter_tokens[label]
        return out

    def _single_letter_tokens(self) -> dict[str, int]:
        """Every capital letter's own token, in one pass over the vocabulary."""
        found: dict[str, int] = {}
        for token in range(self.llm.n_vocab()):
            piece = self.llm.detokenize([token])
            if len(piece) == 1 and b"A" <= piece <= b"Z":
                found.setdefault(piece.decode(), token)
        return found

    def reset_cache(self) -> None:
        """Forget the evaluated prompt: the next one is evaluated from scratch."""
        self.llm.n_tokens = 0
        self._whole_chunks = 0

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
        """Evaluate ``tokens``, reusing whole cached chunks of the common prefix;
        returns how many positions came from the cache. The answer then depends on
        the prompt alone, not on what the context held before (``aligned_batches``)."""
        common = reusable_prefix(self._held_tokens(), tokens, self.context_size)
        if self.prefill_chunk is None:  # any common prefix, the rest in one go: for measurements only
            prefix = self._keep_prefix(common)
            self.llm.eval(tokens[prefix:])
            return prefix
        prefix = self._keep_prefix(aligned_reuse(common, self._whole_chunks, self.prefill_chunk))
        self._eval_aligned(tokens, prefix)
        # the last position is evaluated again for its logits by llama.cpp's own sampler
        self._whole_chunks = ((len(tokens) - 1) // self.prefill_chunk) * self.prefill_chunk
        return prefix

    def _eval_aligned(self, tokens: list[int], start: int) -> None:
        """Evaluate ``tokens[start:]`` (``start`` positions are in the context) in the
        aligned batches."""
        for a, b in aligned_batches(start, len(tokens), self.prefill_chunk or PREFILL_CHUNK):
            self.llm.eval(tokens[a:b])

    def _held_tokens(self) -> list[int]:
        return self.llm.input_ids[: self.llm.n_tokens].tolist()

    def _keep_prefix(self, prefix: int) -> int:
        """Drop what the context holds past ``prefix`` tokens; returns how many it kept."""
        import llama_cpp

        memory = llama_cpp.llama_get_memory(self.llm.ctx)
        if prefix and not llama_cpp.llama_memory_seq_rm(memory, 0, prefix, -1):
            prefix = 0  # this context cannot drop a suffix: start over
        if prefix == 0:
            llama_cpp.llama_memory_clear(memory, True)
        self.llm.n_tokens = prefix
        return prefix

    def _prefill_with_images(self, request: CompletionRequest) -> tuple[list[int], int]:
        """Evaluate a prompt with images: the vision chat handler's template, the
        projector's tokenization, images through mtmd, text through llama. The text
        before the first image (the task description) reuses the context's common
        prefix as text prompts do; the rest is evaluated every step. Returns the
        prompt as input_ids holds it (IMAGE_POSITION where images went) and the
        number of cached positions."""
        import ctypes

        import llama_cpp
        import llama_cpp.mtmd_cpp as mtmd

        llm, handler = self.llm, self.llm.chat_handler
        text = handler_prompt(handler, request.system, request.user, len(request.images))
        with _mtmd_chunks(handler, text, [path for _, path in request.images]) as chunks:
            positions = sum(int(mtmd.mtmd_input_chunk_get_n_tokens(c)) for c in chunks)
            if positions + 1 > self.context_size:
                raise ModelError(f"prompt of {positions} positions ({len(request.images)} images included) "
                                 f"does not fit the context of {self.context_size}")
            first = _chunk_text_tokens(chunks[0]) or []
            # the first text chunk may be reused whole: an image follows it, so no logits are needed there
            chunk = self.prefill_chunk or PREFILL_CHUNK
            prefix = self._keep_prefix(aligned_reuse(common_prefix(self._held_tokens(), first), self._whole_chunks, chunk))
            self._eval_aligned(first, prefix)
            self._whole_chunks = (len(first) // chunk) * chunk
            for chunk in chunks[1 if first else 0:]:
                tokens = _chunk_text_tokens(chunk)
                if tokens is not None:
                    llm.eval(tokens)
                    continue
                start, end = llm.n_tokens, llama_cpp.llama_pos(0)
                with _quiet_stderr():
                    status = mtmd.mtmd_helper_eval_chunk_single(handler.mtmd_ctx, llm.ctx, chunk, start, 0, llm.n_batch,
                                                                False, ctypes.byref(end))
                if status != 0:
                    raise ModelError(f"llama.cpp could not evaluate an image of the prompt (mtmd: {status})")
                llm.input_ids[start:end.value] = IMAGE_POSITION
                llm.n_tokens = end.value
        return llm.input_ids[: llm.n_tokens].tolist(), prefix

    def complete(self, request: CompletionRequest) -> Completion:
        started = time.perf_counter()
        if request.images:
            self._require_images()
            tokens, cached = self._prefill_with_images(request)
        else:
            tokens = self.tokenize(self.prompt_text(request.system, request.user))
            cached = self._prefill(tokens)
        prefill = time.perf_counter() - started
        if request.constraint is not None and self.grammar_engine == "gbnf":
            return self._complete_gbnf(request, tokens, started, cached, prefill)
        matcher = self.compile_constraint(request.constraint) if request.constraint is not None else None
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
        scores = single_option_scores(labels) if self.action_scores and labels else None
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

    def _complete_gbnf(self, request: CompletionRequest, tokens: list[int], started: float, cached: int,
                       prefill: float) -> Completion:
        """llama.cpp's own grammar sampler; the prompt is already evaluated, so
        create_completion finds it cached and re-evaluates only its last token."""
        from llama_cpp import LlamaGrammar

        grammar = LlamaGrammar.from_string(render_checked_gbnf(request.constraint, self.grammar_dir), verbose=False)
        recorder = (_ScoreRecorder(self.llm, len(tokens), self._letter_token_ids(request.option_labels))
                    if self.action_scores else None)
        result = self.llm.create_completion(
            tokens, max_tokens=request.token_budget(len(tokens), self.context_size), temperature=request.temperature, top_k=0, top_p=1.0, min_p=0.0,
            seed=request.seed, grammar=grammar, repeat_penalty=1.0, logits_processor=[recorder] if recorder else None,
        )
        choice = result["choices"][0]
        usage = result["usage"]
        return Completion(choice["text"], usage["prompt_tokens"], usage["completion_tokens"],
                          time.perf_counter() - started, cached, recorder.scores if recorder else None,
                          "stop" if choice["finish_reason"] == "stop" else "length", prefill)

"""make-data rows as training samples: token ids as the run renders them, the
tokens that make the choice, and the order the rows are drawn in (a function of
the seed and the step only)."""

from __future__ import annotations

import random
import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import MapGPTError
from .make_data import read_rows
from .row_options import row_offered
from .settings import TrainSettings, data_files

@dataclass(frozen=True)
class Sample:
    id: str
    prompt: tuple[int, ...]
    target: tuple[int, ...]
    decision: tuple[int, ...] = ()  # indices into target of the choice's tokens
    action: tuple[int, ...] = ()  # indices into target of the action letter's tokens
    stop: bool = False  # the target's action is the prompt's stop option


def load_rows(path: Path, variant: str, max_rows: int | None = None) -> list[dict]:
    rows = [r for r in read_rows(path) if r["variant"] == variant]
    rows.sort(key=lambda r: r["id"])
    if not rows:
        raise MapGPTError(f"{path} holds no rows of variant {variant!r}")
    return rows[:max_rows] if max_rows else rows


def training_rows(settings: TrainSettings) -> list[dict]:
    """Every data file's rows of the variant, each file's by id, the files in order."""
    rows = [r for path in data_files(settings) for r in load_rows(path, settings.variant)]
    return rows[:settings.max_rows] if settings.max_rows else rows


def batch_rows(n_rows: int, batch: int, step: int, seed: int) -> list[int]:
    """The row indices of optimizer step ``step`` (0-based): epochs of seeded
    permutations laid end to end, so the order depends only on seed and step."""
    out: list[int] = []
    start = step * batch
    epoch, offset = divmod(start, n_rows)
    while len(out) < batch:
        order = list(range(n_rows))
        random.Random(f"{seed}:{epoch}").shuffle(order)
        take = order[offset: offset + batch - len(out)]
        out.extend(take)
        epoch, offset = epoch + 1, 0
    return out


def shared_prefix(samples: list[Sample]) -> int:
    """Tokens every sample's prompt starts with, short of each prompt's last token
    (whose output predicts the first answer token, so it needs the gradient)."""
    first = samples[0].prompt
    n = min(len(s.prompt) for s in samples) - 1
    for s in samples[1:]:
        k = 0
        while k < n and s.prompt[k] == first[k]:
            k += 1
        n = k
    return max(n, 0)


_PLACE_NUMBER = re.compile(r"\bPlace (\d+)")


_ACTION_LETTER = re.compile(r'(?:^Action: ?|"Action": ")([A-Z]+)', re.M)


def decision_spans(target: str) -> tuple[list[tuple[int, int]], tuple[int, int]]:
    """Character spans of an answer's choice: the place numbers its texts name (the
    expert's texts name only the chosen place) and, apart, the last action letter."""
    letters = list(_ACTION_LETTER.finditer(target))
    if not letters:
        raise MapGPTError(f"no action letter in the target {target[-80:]!r}")
    return [m.span(1) for m in _PLACE_NUMBER.finditer(target)], letters[-1].span(1)


def tokens_in(offsets: list[tuple[int, int]], spans: list[tuple[int, int]]) -> tuple[int, ...]:
    """The indices of the tokens (by character offsets) that overlap any span."""
    return tuple(i for i, (a, b) in enumerate(offsets) if any(a < end and start < b for start, end in spans))


def encode(rows: list[dict], engine) -> list[Sample]:
    """Rows as token ids: the prompt as the run renders it (chat template included),
    the answer as the model would generate it, then the end-of-turn token."""
    end = end_token(engine.tokenizer)
    if not getattr(engine.tokenizer, "is_fast", False):
        raise MapGPTError("training needs a fast tokenizer (its character offsets locate the answer's choice)")
    samples = []
    for row in rows:
        system, user = _messages(row)
        prompt = engine.tokenize(engine.chat_prompt(system, user))
        answer = engine.tokenizer(row["target"], add_special_tokens=False, return_offsets_mapping=True)
        places, letter = decision_spans(row["target"])
        action = tokens_in(answer["offset_mapping"], [letter])
        if not action:
            raise MapGPTError(f"row {row['id']}: no token of its target holds the action letter")
        decision = tuple(sorted(set(tokens_in(answer["offset_mapping"], places)) | set(action)))
        stop = any(o.kind == "stop" and o.label == row["target"][slice(*letter)] for o in row_offered(row))
        samples.append(Sample(row["id"], tuple(prompt), tuple(answer["input_ids"]) + (end,), decision, action, stop))
    return samples


def _messages(row: dict) -> tuple[str, str]:
    roles = {m.get("role"): m.get("content", "") for m in row["messages"]}
    if "user" not in roles:
        raise MapGPTError(f"row {row['id']}: no user message")
    return roles.get("system", ""), roles["user"]


def end_token(tokenizer) -> int:
    """The token that closes a chat answer: ``<end_of_turn>`` (Gemma), ``<|im_end|>``
    (ChatML) when the vocabulary has it, else EOS."""
    vocab = tokenizer.get_vocab()
    for name in ("<end_of_turn>", "<|im_end|>", "<|eot_id|>"):
        if name in vocab:
            return vocab[name]
    if tokenizer.eos_token_id is None:
        raise MapGPTError("the tokenizer has no end-of-turn or EOS token to end the answers with")
    return tokenizer.eos_token_id

"""The answer-token loss of a batch, with the prompt prefix the batch shares
evaluated once without gradient.

The loss is the answer tokens' cross-entropy only, and the output layer (most of a
small model's weights: Gemma 3's 262k rows) is applied only at those positions.
Of an answer's ~80 tokens only a few make the choice (the chosen place's number and
the action letter; the rest mostly restate the instruction): ``decision_weight``
scales their share of the loss. The expert stops in few rows (about one in seven of the
captions rows) and the stop is told from a move by the Thought's first words, not by
those tokens: ``stop_weight`` weighs every answer token of the rows where it stops.

Without ``prompt_gradient`` each row's whole prompt is evaluated without gradient too,
and only the answer tokens carry it: the prompt is still read through the adapter, but
the gradient does not reach the adapter through the prompt's positions (it learns what
the answer makes of the prompt, not how the prompt is encoded). That is another
training, not a faster equal one: its losses are the same, its gradients are not; its
backward pass runs over the ~70 answer tokens instead of those and the row's own part
of the prompt (~470 tokens past the shared prefix on the captions rows)."""

from __future__ import annotations

import copy
import inspect
from dataclasses import dataclass, field

from .samples import Sample, shared_prefix

@dataclass
class BatchLoss:
    """Summed cross-entropies of a batch: all answer tokens (``loss``/``tokens``, the
    unweighted figure the loss curve shows), the choice's tokens, and how many rows'
    action letters were the argmax at every one of their tokens (teacher-forced);
    ``row_losses``: each row's summed answer-token cross-entropy, in batch order."""

    loss: float = 0.0
    tokens: int = 0
    decision_loss: float = 0.0
    decision_tokens: int = 0
    actions_right: int = 0
    rows: int = 0
    row_losses: list[float] = field(default_factory=list)


class AnswerLoss:
    """Cross-entropy of the answer tokens of a batch, with the shared prefix's cache
    computed once without gradient."""

    def __init__(self, model, precision: str = "float32", decision_weight: float = 1.0,
                 prompt_gradient: bool = True, stop_weight: float = 1.0):
        import torch

        self.torch = torch
        self.model = model
        inner = model.get_base_model() if hasattr(model, "get_base_model") else model
        self.decoder = inner.get_decoder()
        self.head = inner.get_output_embeddings()
        self.softcap = getattr(inner.config, "final_logit_softcapping", None)
        self.precision = precision
        self.decision_weight = decision_weight
        self.prompt_gradient = prompt_gradient
        self.stop_weight = stop_weight
        # the cache keyword was renamed in transformers 5
        self.cache_kwarg = "cache" if "cache" in inspect.signature(self.decoder.forward).parameters else "past_key_values"

    def _autocast(self):
        return self.torch.autocast("cpu", dtype=self.torch.bfloat16, enabled=self.precision == "bfloat16")

    def _logits(self, hidden):
        logits = self.head(hidden).float()
        if self.softcap:
            logits = self.torch.tanh(logits / self.softcap) * self.softcap
        return logits

    def _weights(self, sample: Sample):
        w = self.torch.ones(len(sample.target))
        if self.decision_weight != 1.0 and sample.decision:
            w[list(sample.decision)] = self.decision_weight
        return w * self.stop_weight if sample.stop else w

    def _read_without_gradient(self, ids: list[int], cache=None):
        """The decoder's cache after reading ``ids`` (past ``cache``, when given),
        with no gradient through them."""
        kwargs = {self.cache_kwarg: cache} if cache is not None else {}
        with self.torch.no_grad(), self._autocast():
            out = self.decoder(input_ids=self.torch.tensor([ids]), use_cache=True, **kwargs)
        return out.get("cache") or out.get("past_key_values")

    def batch(self, samples: list[Sample], *, backward: bool) -> BatchLoss:
        """The batch's summed losses; with ``backward`` the gradients of the weighted
        token-mean loss are accumulated into the model."""
        torch = self.torch
        total_weight = float(sum(self._weights(s).sum() for s in samples))
        p = shared_prefix(samples)
        prefix_cache = self._read_without_gradient(samples[0].prompt[:p]) if p > 0 else None
        result = BatchLoss(rows=len(samples))
        # the rows' tails run one at a time on purpose: as one right-padded batch they
        # gave the same losses but took 20.3 s instead of 16.1 s a step of 8 rows on
        # 2 CPU cores (eval/bench_train.py --variant no-map)
        for s in samples:
            full = list(s.prompt) + list(s.target)
            cache = copy.deepcopy(prefix_cache) if prefix_cache is not None else None
            start = p
            if not self.prompt_gradient and len(s.prompt) - 1 > p:
                start = len(s.prompt) - 1
                cache = self._read_without_gradient(full[p:start], cache)
            ids = torch.tensor([full[start:-1]])
            with torch.set_grad_enabled(backward), self._autocast():
                hidden = self.decoder(input_ids=ids, use_cache=cache is not None,
                                      **{self.cache_kwarg: cache}).last_hidden_state[0]
                first = len(s.prompt) - 1 - start
                logits = self._logits(hidden[first:])
                target = torch.tensor(s.target)
                per_token = torch.nn.functional.cross_entropy(logits, target, reduction="none")
            if backward:
                ((per_token * self._weights(s)).sum() / total_weight).backward()
            per_token = per_token.detach()
            result.row_losses.append(float(per_token.sum()))
            result.loss += result.row_losses[-1]
            result.tokens += len(s.target)
            if s.decision:
                result.decision_loss += float(per_token[list(s.decision)].sum())
                result.decision_tokens += len(s.decision)
            if s.action:
                picked = logits.detach()[list(s.action)].argmax(-1)
                result.actions_right += bool((picked == target[list(s.action)]).all())
        return result

"""LoRA training of a navigator on make-data rows, on a CPU, in resumable pieces.

The loss is the answer tokens' cross-entropy only, and the output layer (most of a
small model's weights: Gemma 3's 262k rows) is applied only at those positions.
Of an answer's ~100 tokens only a few make the choice (the chosen place's number and
the action letter; the rest mostly restate the instruction): ``decision_weight``
scales their share of the loss.
The prompt prefix the rows of a batch share (the task description) is evaluated
once per batch without gradient and its cache reused by every row, so most of each
prompt costs one forward pass per batch instead of a forward and backward per row.

Everything a run's weights depend on is in ``settings.json``; the data order is a
function of the seed and the step, and a checkpoint holds the adapter, the
optimizer and the loss history, so a run killed and resumed ends with the same
adapter as an uninterrupted one.
"""

from __future__ import annotations

import copy
import json
import os
import random
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import MapGPTError
from ..identity import file_digest, path_digest
from .make_data import read_rows

LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
CHECKPOINT = "checkpoint"


@dataclass(frozen=True)
class TrainSettings:
    """What the trained adapter depends on (a resume must match every field)."""

    data: str | tuple[str, ...]  # a make-data file, or several in order (a DAgger round's rows with the earlier rounds')
    data_sha256: str | tuple[str, ...]
    model: str
    model_sha256: str
    variant: str = "map"
    seed: int = 0
    steps: int = 100
    batch: int = 8
    lr: float = 2e-4
    rank: int = 8
    alpha: int = 16
    targets: tuple[str, ...] = LORA_TARGETS
    precision: str = "bfloat16"  # CPU autocast, or float32
    max_rows: int | None = None
    decision_weight: float = 1.0  # the loss weight of the choice's tokens (decision_spans), the rest 1
    init_adapter: str | None = None  # the LoRA the training starts from (a peft folder or a LoRA GGUF), else peft's init
    init_sha256: str | None = None


@dataclass(frozen=True)
class Sample:
    id: str
    prompt: tuple[int, ...]
    target: tuple[int, ...]
    decision: tuple[int, ...] = ()  # indices into target of the choice's tokens
    action: tuple[int, ...] = ()  # indices into target of the action letter's tokens


@dataclass
class BatchLoss:
    """Summed cross-entropies of a batch: all answer tokens (``loss``/``tokens``, the
    unweighted figure the loss curve shows), the choice's tokens, and how many rows'
    action letters were the argmax at every one of their tokens (teacher-forced)."""

    loss: float = 0.0
    tokens: int = 0
    decision_loss: float = 0.0
    decision_tokens: int = 0
    actions_right: int = 0
    rows: int = 0


@dataclass
class History:
    steps: list[dict] = field(default_factory=list)
    validation: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    pieces: int = 0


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
        samples.append(Sample(row["id"], tuple(prompt), tuple(answer["input_ids"]) + (end,), decision, action))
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


class AnswerLoss:
    """Cross-entropy of the answer tokens of a batch, with the shared prefix's cache
    computed once without gradient."""

    def __init__(self, model, precision: str = "float32", decision_weight: float = 1.0):
        import torch

        self.torch = torch
        self.model = model
        inner = model.get_base_model() if hasattr(model, "get_base_model") else model
        self.decoder = inner.get_decoder()
        self.head = inner.get_output_embeddings()
        self.softcap = getattr(inner.config, "final_logit_softcapping", None)
        self.precision = precision
        self.decision_weight = decision_weight
        import inspect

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
        return w

    def batch(self, samples: list[Sample], *, backward: bool) -> BatchLoss:
        """The batch's summed losses; with ``backward`` the gradients of the weighted
        token-mean loss are accumulated into the model."""
        torch = self.torch
        total_weight = float(sum(self._weights(s).sum() for s in samples))
        p = shared_prefix(samples)
        prefix_cache = None
        if p > 0:
            with torch.no_grad(), self._autocast():
                out = self.decoder(input_ids=torch.tensor([samples[0].prompt[:p]]), use_cache=True)
                prefix_cache = out.get("cache") or out.get("past_key_values")
        result = BatchLoss(rows=len(samples))
        # the rows' tails run one at a time on purpose: as one right-padded batch they
        # gave the same losses but took 20.3 s instead of 16.1 s a step of 8 rows on
        # 2 CPU cores (eval/bench_train.py --variant no-map)
        for s in samples:
            full = list(s.prompt) + list(s.target)
            ids = torch.tensor([full[p:-1]])
            cache = copy.deepcopy(prefix_cache) if prefix_cache is not None else None
            with torch.set_grad_enabled(backward), self._autocast():
                hidden = self.decoder(input_ids=ids, use_cache=cache is not None,
                                      **{self.cache_kwarg: cache}).last_hidden_state[0]
                first = len(s.prompt) - 1 - p
                logits = self._logits(hidden[first:])
                target = torch.tensor(s.target)
                per_token = torch.nn.functional.cross_entropy(logits, target, reduction="none")
            if backward:
                ((per_token * self._weights(s)).sum() / total_weight).backward()
            per_token = per_token.detach()
            result.loss += float(per_token.sum())
            result.tokens += len(s.target)
            if s.decision:
                result.decision_loss += float(per_token[list(s.decision)].sum())
                result.decision_tokens += len(s.decision)
            if s.action:
                picked = logits.detach()[list(s.action)].argmax(-1)
                result.actions_right += bool((picked == target[list(s.action)]).all())
        return result


def trainable(model):
    return [p for p in model.parameters() if p.requires_grad]


def attach_lora(model, settings: TrainSettings):
    from peft import LoraConfig, get_peft_model

    present = {name.rsplit(".", 1)[-1] for name, _ in model.named_modules()}
    targets = [t for t in settings.targets if t in present]
    if not targets:
        raise MapGPTError(f"the model has none of the LoRA target modules {', '.join(settings.targets)}")
    config = LoraConfig(r=settings.rank, lora_alpha=settings.alpha, lora_dropout=0.0, target_modules=targets,
                        bias="none", task_type="CAUSAL_LM")
    return get_peft_model(model, config)


def lora_state(model) -> dict:
    from peft import get_peft_model_state_dict

    return {k: v.detach().clone() for k, v in get_peft_model_state_dict(model).items()}


def _write_checkpoint(output: Path, model, optimizer, step: int, history: History) -> None:
    import torch

    tmp = output / (CHECKPOINT + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    torch.save({"lora": lora_state(model), "optimizer": optimizer.state_dict(), "step": step}, tmp / "state.pt")
    (tmp / "history.json").write_text(json.dumps(asdict(history)))
    final = output / CHECKPOINT
    old = output / (CHECKPOINT + ".old")
    if final.exists():
        final.replace(old)
    tmp.replace(final)
    if old.exists():
        shutil.rmtree(old)


def _read_checkpoint(output: Path):
    import torch

    folder = output / CHECKPOINT
    if not folder.exists() and (output / (CHECKPOINT + ".old")).exists():
        folder = output / (CHECKPOINT + ".old")  # killed between the two renames
    if not folder.exists():
        return None
    state = torch.load(folder / "state.pt", weights_only=True)
    history = History(**json.loads((folder / "history.json").read_text()))
    return state, history


REQUIRED_SETTINGS = ("data", "data_sha256", "model", "model_sha256")


def recorded_settings(folder: Path) -> dict:
    """A training run's ``settings.json``, where a field added since the run was
    written holds its default."""
    path = Path(folder) / "settings.json"
    if not path.is_file():
        raise MapGPTError(f"{folder} holds no training run ({path} is missing)")
    defaults = json.loads(json.dumps(asdict(TrainSettings(**{k: "" for k in REQUIRED_SETTINGS}))))
    return {**{k: v for k, v in defaults.items() if k not in REQUIRED_SETTINGS}, **json.loads(path.read_text())}


def check_settings(output: Path, settings: TrainSettings) -> None:
    mine = json.loads(json.dumps(asdict(settings)))
    if (output / "settings.json").is_file():
        theirs = recorded_settings(output)
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        if diff:
            raise MapGPTError(f"{output} holds a training run with other settings ({', '.join(diff)}): "
                              "use another --output, or the same settings to resume it")
    else:
        output.mkdir(parents=True, exist_ok=True)
        (output / "settings.json").write_text(json.dumps(mine, indent=2) + "\n")


def load_rows(path: Path, variant: str, max_rows: int | None = None) -> list[dict]:
    rows = [r for r in read_rows(path) if r["variant"] == variant]
    rows.sort(key=lambda r: r["id"])
    if not rows:
        raise MapGPTError(f"{path} holds no rows of variant {variant!r}")
    return rows[:max_rows] if max_rows else rows


def data_files(settings: TrainSettings | dict) -> list[Path]:
    """The data files of a training's settings (or its ``settings.json``), in order."""
    data = settings["data"] if isinstance(settings, dict) else settings.data
    return [Path(data)] if isinstance(data, str) else [Path(d) for d in data]


def training_rows(settings: TrainSettings) -> list[dict]:
    """Every data file's rows of the variant, each file's by id, the files in order."""
    rows = [r for path in data_files(settings) for r in load_rows(path, settings.variant)]
    return rows[:settings.max_rows] if settings.max_rows else rows


def adapter_digest(path: Path) -> str:
    path = Path(path)
    return file_digest(path / "adapter_model.safetensors" if path.is_dir() else path)


def initial_lora(model, path: Path, settings: TrainSettings) -> dict:
    """The state dict of the LoRA a training starts from, read for ``model`` (the
    base, before peft wraps it), refused unless its rank, alpha and adapted layers
    are the ones ``settings`` trains."""
    path = Path(path)
    if path.is_file():
        from .lora_gguf import read_lora_gguf

        rank, alpha, modules, state = read_lora_gguf(model, path)
    else:
        config_file, weights = path / "adapter_config.json", path / "adapter_model.safetensors"
        if not (config_file.is_file() and weights.is_file()):
            raise MapGPTError(f"--init-adapter {path} is neither a LoRA GGUF nor a peft adapter folder "
                              "(adapter_config.json and adapter_model.safetensors)")
        from safetensors.torch import load_file

        config = json.loads(config_file.read_text())
        rank, alpha, modules = config.get("r"), config.get("lora_alpha"), config.get("target_modules") or []
        modules = [modules] if isinstance(modules, str) else modules
        state = load_file(str(weights))
    if (rank, float(alpha)) != (settings.rank, float(settings.alpha)):
        raise MapGPTError(f"--init-adapter {path} has LoRA rank {rank} and alpha {alpha}; this training has "
                          f"--rank {settings.rank} --alpha {settings.alpha}: give the adapter's")
    present = {name.rsplit(".", 1)[-1] for name, _ in model.named_modules()}
    wanted = {t for t in settings.targets if t in present}
    theirs = {m.rsplit(".", 1)[-1] for m in modules}
    if theirs != wanted:
        raise MapGPTError(f"--init-adapter {path} adapts {', '.join(sorted(theirs))}; this training adapts "
                          f"{', '.join(sorted(wanted))}")
    return state


def load_initial_lora(model, state: dict, path: str) -> None:
    """Set ``model``'s (peft-wrapped) LoRA weights to ``state``: every one of them."""
    from peft import set_peft_model_state_dict

    result = set_peft_model_state_dict(model, state)
    if getattr(result, "unexpected_keys", None):
        raise MapGPTError(f"--init-adapter {path}: this model has no {', '.join(result.unexpected_keys[:3])}")
    missing = set(lora_state(model)) - set(state)
    if missing:
        raise MapGPTError(f"--init-adapter {path} holds {len(state)} of the {len(lora_state(model))} LoRA tensors "
                          f"this training has (none for {sorted(missing)[0]})")


def train(settings: TrainSettings, model, engine, output: Path, *, heldout: Path | None = None,
          val_rows: int = 16, checkpoint_every: int = 25, time_budget: float | None = None,
          stop_at: int | None = None, progress: bool = True) -> dict:
    """Train (or resume) to ``settings.steps`` optimizer steps; ``time_budget``
    (seconds) or ``stop_at`` (a step) end this piece early after a checkpoint.
    ``model`` is the base causal LM, ``engine`` its ``hf.TransformersEngine`` (chat
    template and tokenizer as the run uses them)."""
    import torch
    from tqdm import tqdm

    from ..provenance import code_version

    code = code_version()  # now: the checkout may move on while a piece runs for hours
    check_settings(output, settings)
    samples = encode(training_rows(settings), engine)
    val = encode(load_rows(heldout, settings.variant)[:val_rows], engine) if heldout else []
    resumed = _read_checkpoint(output)
    start = None
    if settings.init_adapter and resumed is None:
        start = initial_lora(model, Path(settings.init_adapter), settings)
    torch.manual_seed(settings.seed)
    model = attach_lora(model, settings)
    if start is not None:
        load_initial_lora(model, start, settings.init_adapter)
    optimizer = torch.optim.AdamW(trainable(model), lr=settings.lr, weight_decay=0.0)
    loss_fn = AnswerLoss(model, settings.precision, settings.decision_weight)
    step, history = 0, History()
    if resumed is not None:
        state, history = resumed
        from peft import set_peft_model_state_dict

        set_peft_model_state_dict(model, state["lora"])
        optimizer.load_state_dict(state["optimizer"])
        step = state["step"]
    history.pieces += 1
    started = time.monotonic()
    piece_start = step
    bar = tqdm(total=settings.steps, initial=step, desc="train", unit="step", disable=not progress)
    tokens_seen = 0
    stopped = "done"
    try:
        while step < settings.steps:
            t0 = time.monotonic()
            batch = [samples[i] for i in batch_rows(len(samples), settings.batch, step, settings.seed)]
            model.train()
            optimizer.zero_grad(set_to_none=True)
            got = loss_fn.batch(batch, backward=True)
            loss_sum, n_tokens = got.loss, got.tokens
            optimizer.step()
            step += 1
            seconds = time.monotonic() - t0
            tokens = sum(len(s.prompt) + len(s.target) for s in batch)
            tokens_seen += tokens
            history.steps.append({"step": step, "loss": loss_sum / n_tokens, "seconds": round(seconds, 3),
                                  "tokens": tokens})
            bar.update(1)
            bar.set_postfix(loss=f"{loss_sum / n_tokens:.3f}", tok_s=f"{tokens / seconds:.0f}")
            elapsed = time.monotonic() - started
            out_of_time = time_budget is not None and elapsed + seconds > time_budget
            halt = stop_at is not None and step >= stop_at
            if step % checkpoint_every == 0 or step == settings.steps or out_of_time or halt:
                if val and (step % checkpoint_every == 0 or step == settings.steps):
                    model.eval()
                    with torch.no_grad():
                        got = loss_fn.batch(val, backward=False)
                    history.validation.append({
                        "step": step, "loss": got.loss / got.tokens,
                        "decision_loss": got.decision_loss / got.decision_tokens if got.decision_tokens else None,
                        "action_accuracy": got.actions_right / got.rows})
                history.seconds += time.monotonic() - started
                started = time.monotonic()
                _write_checkpoint(output, model, optimizer, step, history)
                if step % checkpoint_every == 0:
                    # each checkpoint's adapter stays, for the learning curve
                    model.save_pretrained(output / "snapshots" / f"step-{step:05d}")
            if step < settings.steps and (out_of_time or halt):
                stopped = "time budget" if out_of_time else f"stopped at step {step}"
                break
    finally:
        bar.close()
    summary = {"step": step, "steps": settings.steps, "stopped": stopped, "pieces": history.pieces,
               "code": code,
               "this_piece_steps": step - piece_start, "train_seconds": round(history.seconds, 1),
               "samples_per_hour": round(3600 * step * settings.batch / history.seconds, 1) if history.seconds else None,
               "last_loss": history.steps[-1]["loss"] if history.steps else None,
               "validation": history.validation[-1] if history.validation else None}
    if step >= settings.steps:
        finish(output, model, history, settings, code)
    (output / "train.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def finish(output: Path, model, history: History, settings: TrainSettings, code: dict) -> None:
    """The adapter (peft format) and the loss curve of a finished run; ``code``: the
    code of the piece that finished it."""
    model.save_pretrained(output / "adapter")
    meta = {"settings": asdict(settings), "code": code, "train_seconds": round(history.seconds, 1),
            "pieces": history.pieces, "final_loss": history.steps[-1]["loss"] if history.steps else None,
            "validation": history.validation}
    (output / "adapter" / "training.json").write_text(json.dumps(meta, indent=2) + "\n")
    plot_losses(history, output / "loss.png")


def plot_losses(history: History, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MapGPTError("the loss curve needs matplotlib (the [train] extra)") from None
    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = [h["step"] for h in history.steps]
    losses = [h["loss"] for h in history.steps]
    if losses:
        window = max(1, len(losses) // 20)
        smooth = [sum(losses[max(0, i - window + 1): i + 1]) / len(losses[max(0, i - window + 1): i + 1])
                  for i in range(len(losses))]
        ax.plot(steps, losses, color="#bbb", lw=0.8, label="train (batch)")
        ax.plot(steps, smooth, color="#1f77b4", lw=1.5, label=f"train (mean of {window})")
    if history.validation:
        ax.plot([v["step"] for v in history.validation], [v["loss"] for v in history.validation], "o-",
                color="#d62728", label="held-out scans")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("answer-token loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def settings_for(data: Path | list[Path], model_path: Path, *, init_adapter: Path | None = None,
                 **kwargs) -> TrainSettings:
    """``data``: one make-data file, or several (their rows in that order)."""
    files = [Path(d) for d in data] if isinstance(data, (list, tuple)) else [Path(data)]
    names = tuple(str(f.resolve()) for f in files)
    digests = tuple(file_digest(f) for f in files)
    if init_adapter is not None:
        kwargs.update(init_adapter=str(Path(init_adapter).resolve()), init_sha256=adapter_digest(init_adapter))
    return TrainSettings(data=names[0] if len(files) == 1 else names,
                         data_sha256=digests[0] if len(files) == 1 else digests,
                         model=str(model_path), model_sha256=path_digest(model_path), **kwargs)


def set_threads(threads: int | None) -> None:
    import torch

    torch.set_num_threads(threads or os.cpu_count() or 1)


"""LoRA training of a navigator on make-data rows, on a CPU, in resumable pieces.

Everything a run's weights depend on is in ``settings.json`` (``settings``); the
data order is a function of the seed and the step (``samples``), and a checkpoint
holds the adapter, the optimizer and the loss history (``checkpoints``), so a run
killed and resumed ends with the same adapter as an uninterrupted one. The loss is
in ``loss``."""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path

from ..errors import MapGPTError
from .adapter import attach_lora, initial_lora, load_initial_lora, trainable
from .checkpoints import History, read_checkpoint, write_checkpoint
from .loss import AnswerLoss
from .samples import batch_rows, encode, load_rows, training_rows
from .settings import TrainSettings, check_settings, learning_rate


def train(settings: TrainSettings, model, engine, output: Path, *, heldout: Path | None = None,
          val_rows: int = 16, checkpoint_every: int = 25, time_budget: float | None = None,
          stop_at: int | None = None, progress: bool = True) -> dict:
    """Train (or resume) to ``settings.steps`` optimizer steps; ``time_budget``
    (seconds) or ``stop_at`` (a step) end this piece early after a checkpoint.
    ``model`` is the base causal LM, ``engine`` its ``hf.TransformersEngine`` (chat
    template and tokenizer as the run uses them)."""
    import torch
    from tqdm import tqdm

    from ..provenance import library_versions, record_code

    check_settings(output, settings)
    code = record_code(output)  # now: the checkout may move on while a piece runs for hours
    code["libraries"] = library_versions(("torch", "transformers", "peft"))
    samples = encode(training_rows(settings), engine)
    val = encode(load_rows(heldout, settings.variant)[:val_rows], engine) if heldout else []
    resumed = read_checkpoint(output)
    start = None
    if settings.init_adapter and resumed is None:
        start = initial_lora(model, Path(settings.init_adapter), settings)
    torch.manual_seed(settings.seed)
    model = attach_lora(model, settings)
    if start is not None:
        load_initial_lora(model, start, settings.init_adapter)
    optimizer = torch.optim.AdamW(trainable(model), lr=settings.lr, weight_decay=0.0)
    loss_fn = AnswerLoss(model, settings.precision, settings.decision_weight, settings.prompt_gradient,
                         settings.stop_weight)
    step, history = 0, History()
    if resumed is not None:
        state, history = resumed
        from peft import set_peft_model_state_dict

        set_peft_model_state_dict(model, state["lora"])
        optimizer.load_state_dict(state["optimizer"])
        step = state["step"]
    history.pieces += 1
    history.code.append({"piece": history.pieces, "from_step": step, **code})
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
            for group in optimizer.param_groups:  # from the step alone, so a resumed run has the same rates
                group["lr"] = learning_rate(settings.lr, settings.warmup, step)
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
                write_checkpoint(output, model, optimizer, step, history)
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
    code of the piece that finished it, ``pieces_code`` every piece's, with the
    patches of pieces run on a changed checkout copied beside the record."""
    import shutil

    model.save_pretrained(output / "adapter")
    for piece in history.code:
        if piece.get("diff"):
            shutil.copyfile(output / piece["diff"], output / "adapter" / piece["diff"])
    meta = {"settings": asdict(settings), "code": code, "pieces_code": history.code,
            "train_seconds": round(history.seconds, 1),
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


def set_threads(threads: int | None) -> None:
    import torch

    torch.set_num_threads(threads or os.cpu_count() or 1)

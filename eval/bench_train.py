"""Training samples an hour on this machine, float32 against bfloat16 autocast, with
the gradient through each row's prompt or through its answer only.

    python eval/bench_train.py [--data DIR] [--variant map] [--steps 3] [--batch 8] [--threads N]
                               [--precisions float32,bfloat16] [--gradients prompt,answer]

Makes demo training data (unless ``--data`` names a make-data folder), loads the
default Gemma 3 270M from its GGUF into transformers once, then for each precision
attaches a fresh LoRA (seed 0) and times ``--steps`` optimizer steps of ``--batch``
rows, as ``mapgpt-local train`` runs them (shared prefix cached, output layer at
the answer tokens only; ``answer``: as ``train --no-prompt-gradient`` runs them, the
same losses by another gradient). Prints a line per setting, then one JSON line, which
says whether this CPU has native bfloat16 (what ``train --precision auto`` reads;
without it a bfloat16 step is emulated, about a hundred times slower: time it with
``--steps 1``). Run it alone: other processes on the cores change the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="a make-data folder (default: demo data, made here)")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--precisions", default="float32,bfloat16")
    parser.add_argument("--gradients", default="prompt",
                        help="prompt (train's default), answer (train --no-prompt-gradient), or both: prompt,answer")
    parser.add_argument("--variant", default="map", help="the make-data variant whose rows are timed (map, no-map, ...)")
    args = parser.parse_args()

    import torch

    from mapgpt_local.llm import hf
    from mapgpt_local.llm.registry import ModelRegistry
    from mapgpt_local.navigator.loss import AnswerLoss
    from mapgpt_local.navigator.precision import cpu_flags, native_bfloat16
    from mapgpt_local.navigator.settings import TrainSettings
    from mapgpt_local.navigator.adapter import attach_lora
    from mapgpt_local.navigator.samples import batch_rows, encode, load_rows

    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "data"
            subprocess.run([sys.executable, "-m", "mapgpt_local", "make-data", "--output", str(data), "--quiet"],
                           cwd=ROOT, check=True, capture_output=True)
        started = time.monotonic()
        model, engine = hf.load_for_training(ModelRegistry.load().resolve_base(None, backend="transformers"))
        load_seconds = time.monotonic() - started
        samples = encode(load_rows(data / "train.jsonl", args.variant), engine)
    figures = {"load_seconds": round(load_seconds, 1), "threads": torch.get_num_threads(), "batch": args.batch,
               "native_bfloat16": native_bfloat16(cpu_flags()),
               "prompt_tokens_mean": round(sum(len(s.prompt) for s in samples) / len(samples), 1),
               "answer_tokens_mean": round(sum(len(s.target) for s in samples) / len(samples), 1)}
    gradients = args.gradients.split(",")
    if set(gradients) - {"prompt", "answer"}:
        sys.exit(f"--gradients {args.gradients!r}: give prompt, answer or prompt,answer")
    for precision, gradient in [(p, g) for p in args.precisions.split(",") for g in gradients]:
        name = precision if gradient == "prompt" else f"{precision}, answer only"
        torch.manual_seed(0)
        settings = TrainSettings(data="-", data_sha256="-", model="-", model_sha256="-", precision=precision)
        peft_model = attach_lora(model, settings)
        optimizer = torch.optim.AdamW([p for p in peft_model.parameters() if p.requires_grad], lr=2e-4)
        loss_fn = AnswerLoss(peft_model, precision, prompt_gradient=gradient == "prompt")
        seconds, losses = [], []
        for step in range(args.steps):
            batch = [samples[i] for i in batch_rows(len(samples), args.batch, step, 0)]
            t0 = time.monotonic()
            optimizer.zero_grad(set_to_none=True)
            got = loss_fn.batch(batch, backward=True)
            optimizer.step()
            seconds.append(time.monotonic() - t0)
            losses.append(got.loss / got.tokens)
        per_step = sum(seconds[1:]) / max(1, len(seconds) - 1) if len(seconds) > 1 else seconds[0]
        figures[name] = {"seconds_per_step": round(per_step, 2),
                         "samples_per_hour": round(3600 * args.batch / per_step, 1),
                         "losses": [round(x, 4) for x in losses]}
        print(f"{name:>21}: {per_step:.2f} s per step of {args.batch} rows = "
              f"{3600 * args.batch / per_step:.0f} samples/h; losses {', '.join(f'{x:.3f}' for x in losses)}")
        model = peft_model.unload()  # the base model back, without this adapter
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Copy a trained adapter into models/ with its record, for the registry's navigator.

    python eval/ship_navigator.py --train DIR [--step N] [--name gemma3-270m-nav] [--models models] [--base MODEL]

Takes the training run's finished ``adapter/`` (or snapshot ``step-N``), writes
``models/<name>/``: its llama.cpp LoRA GGUF in f16 (``adapter.gguf``, which the
transformers backend applies through peft too), and ``training.json`` (base model,
the training and data commands, steps, wall time, losses, the code of every
training piece that led to that step, with the patch of any piece run on a changed
checkout copied beside it, and the code that shipped it). Then sets the
``training`` record of the registry entries ``<name>`` and ``<name>-hf``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapgpt_local.identity import file_digest  # noqa: E402
from mapgpt_local.errors import MapGPTError  # noqa: E402
from mapgpt_local.navigator.settings import data_files, recorded_settings  # noqa: E402
from mapgpt_local.provenance import code_version  # noqa: E402


def _as_list(value) -> list:
    return [value] if isinstance(value, str) else list(value)


def _make_data_command(made: dict, output: str) -> str:
    flags = [f"--dataset {made['dataset']}", "--data-dir DATA", f"--split {made['split']}"]
    for key in ("per_scene", "sample", "limit", "scans"):
        if made.get(key):
            flags.append(f"--{key.replace('_', '-')} {made[key]}")
    flags += [f"--seed {made['seed']}", f"--detour {made['detour']}", f"--variants {made['variants']}",
              f"--holdout-scans {made['holdout_scans']}"]
    if made.get("student"):
        flags += ["--student", f"--lora {made['lora']}", f"--beta {made['beta']}"]
    if made.get("captions"):
        flags.append(f"--captions {made['captions']}")
    if made.get("objects", "auto") != "auto":
        flags.append(f"--objects {made['objects']}")
    if made.get("expert_thought", "full") != "full":
        flags.append(f"--expert-thought {made['expert_thought']}")
    if made.get("expert_plan", "next") != "next":
        flags.append(f"--expert-plan {made['expert_plan']}")
    flags.append(f"--output {output}")
    return "mapgpt-local make-data " + " ".join(flags)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", type=Path, required=True)
    parser.add_argument("--step", type=int, default=None, help="a snapshot (default: the finished adapter)")
    parser.add_argument("--name", default="gemma3-270m-nav")
    parser.add_argument("--models", type=Path, default=ROOT / "models",
                        help="the models folder whose registry.json names the entries")
    parser.add_argument("--base", default=None,
                        help="the llama.cpp base model the adapter was trained on (default: the registry's base)")
    args = parser.parse_args()
    source = args.train / "snapshots" / f"step-{args.step:05d}" if args.step else args.train / "adapter"
    if not (source / "adapter_model.safetensors").is_file():
        sys.exit(f"{source} holds no adapter")
    try:
        settings = recorded_settings(args.train)
    except MapGPTError as exc:
        sys.exit(str(exc))
    history = json.loads((args.train / "checkpoint" / "history.json").read_text())
    step = args.step or settings["steps"]
    pieces = [p for p in history.get("code", []) if p["from_step"] < step]
    if not pieces:
        sys.exit(f"{args.train}'s history records no training code (trained before pieces recorded it): "
                 "train it again to ship it")
    missing = [p["diff"] for p in pieces if p.get("diff") and not (args.train / p["diff"]).is_file()]
    if missing:
        sys.exit(f"{args.train} lacks {missing[0]}, the patch its training ran with")
    folders = [f.parent for f in data_files(settings)]
    summaries = [json.loads((f / "summary.json").read_text()) for f in folders]
    losses = [h for h in history["steps"] if h["step"] <= step]
    seconds = sum(h["seconds"] for h in losses)
    registry_path = args.models / "registry.json"
    registry = json.loads(registry_path.read_text())
    entries = [e for e in registry["models"] if e["name"] in (args.name, f"{args.name}-hf")]
    if len(entries) != 2:
        sys.exit(f"{registry_path} needs entries {args.name} and {args.name}-hf")
    target = args.models / args.name
    # written beside the shipped adapter and swapped in at the end, so a failure leaves it as it was
    staged = args.models / f".{args.name}.new"
    if staged.exists():
        shutil.rmtree(staged)
    staged.mkdir(parents=True)
    # one f16 LoRA GGUF serves both backends (transformers applies it through peft)
    export = subprocess.run([sys.executable, "-m", "mapgpt_local", "export-lora", str(source), "--dtype", "f16",
                             "--output", str(staged / "adapter.gguf"), *(["--base", args.base] if args.base else [])],
                            cwd=ROOT, capture_output=True, text=True)
    if export.returncode != 0:
        shutil.rmtree(staged)
        sys.exit(f"export-lora of {source} failed:\n{export.stderr}")
    record = {
        "base": args.base or "gemma3-270m (Gemma 3 270M base, Q4_K_M GGUF; trained on its transformers dequantisation)",
        "train_command": (f"mapgpt-local train --data {' '.join(f.name for f in folders)} --output "
                          f"{args.train.name} --steps {settings['steps']} --batch {settings['batch']} "
                          f"--lr {settings['lr']} --rank {settings['rank']} --alpha {settings['alpha']} "
                          f"--variant {settings['variant']} --seed {settings['seed']} "
                          f"--precision {settings['precision']}"
                          + (f" --max-rows {settings['max_rows']}" if settings.get("max_rows") else "")
                          + (f" --warmup {settings['warmup']}" if settings.get("warmup") else "")
                          + (f" --decision-weight {settings['decision_weight']}"
                             if settings.get("decision_weight", 1.0) != 1.0 else "")
                          + ("" if settings.get("prompt_gradient", True) else " --no-prompt-gradient")
                          + (f" --stop-weight {settings['stop_weight']}" if settings.get("stop_weight", 1.0) != 1.0 else "")
                          + (f" --init-adapter {settings['init_adapter']}" if settings.get("init_adapter") else "")),
        **({"init_adapter_sha256": settings["init_sha256"]} if settings.get("init_adapter") else {}),
        "data_command": " && ".join(_make_data_command(d["settings"], f.name) for d, f in zip(summaries, folders)),
        "data": [{"folder": f.name,
                  "make_data_settings": {k: d["settings"].get(k) for k in
                                         ("dataset", "split", "per_scene", "sample", "seed", "detour", "variants",
                                          "holdout_scans", "student", "beta", "lora", "options_layout", "system")}
                                      | {"expert_thought": d["settings"].get("expert_thought", "full"),
                                         "expert_plan": d["settings"].get("expert_plan", "next")},
                  "rows": d["rows"], "holdout_scans": d["holdout_scans"], "sha256": digest}
                 for d, f, digest in zip(summaries, folders, _as_list(settings["data_sha256"]))],
        "observations": summaries[0]["settings"].get("observations"),
        "steps": step,
        "of_steps": settings["steps"],
        "samples": step * settings["batch"],
        "train_seconds": round(seconds, 1),
        "first_loss": losses[0]["loss"] if losses else None,
        "last_loss": losses[-1]["loss"] if losses else None,
        "validation": [v for v in history["validation"] if v["step"] <= step],
        "adapter_gguf_sha256": file_digest(staged / "adapter.gguf"),
        "trained_by": pieces,
        "shipped_by": code_version(),
    }
    for piece in pieces:
        if piece.get("diff"):
            shutil.copyfile(args.train / piece["diff"], staged / piece["diff"])
    (staged / "training.json").write_text(json.dumps(record, indent=2) + "\n")
    if target.exists():
        shutil.rmtree(target)
    staged.rename(target)
    for entry in entries:
        entry["training"] = {k: record[k] for k in ("train_command", "steps", "of_steps", "samples",
                                                    "train_seconds", "last_loss")}
        if record["observations"]:
            entry["training"]["observations"] = record["observations"]
    registry_path.write_text(json.dumps(registry, indent=2) + "\n")
    print(f"wrote {target} (step {step}, {record['samples']} samples, {seconds / 3600:.2f} h)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The LoRA adapter a training trains: attached with peft, read back, or started
from a given adapter (a peft folder or a LoRA GGUF)."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import MapGPTError
from .settings import TrainSettings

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

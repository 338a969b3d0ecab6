"""A peft LoRA adapter as a llama.cpp LoRA GGUF, written with the ``gguf`` package.

llama.cpp reads an adapter as ``<base tensor>.lora_a`` / ``.lora_b`` pairs (A of
shape rank x in, B of shape out x rank, as peft stores them) under the base
model's architecture, with ``adapter.lora.alpha``; it applies ``scale * alpha /
rank * B A``. Tensor names come from ``gguf``'s own map of Hugging Face names, and
each pair is checked against the base GGUF's tensor before anything is written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import MapGPTError

# llama.cpp's converter stores these architectures' q/k rows permuted for its rope
# layout (transformers undoes it when it reads the GGUF); a LoRA's B rows follow.
_PERMUTED_QK = {"llama"}


def _arch_of(reader) -> str:
    field = reader.fields.get("general.architecture")
    if field is None:
        raise MapGPTError("the base GGUF has no general.architecture")
    return field.contents()


def _permute(rows: np.ndarray, n_head: int) -> np.ndarray:
    return rows.reshape(n_head, 2, rows.shape[0] // n_head // 2, *rows.shape[1:]).swapaxes(1, 2).reshape(rows.shape)


def read_adapter(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    config_path, weights_path = folder / "adapter_config.json", folder / "adapter_model.safetensors"
    for p in (config_path, weights_path):
        if not p.is_file():
            raise MapGPTError(f"{folder} is not a peft adapter folder: {p.name} is missing")
    from safetensors.numpy import load_file

    return json.loads(config_path.read_text()), load_file(str(weights_path))


def gguf_pairs(config: dict, tensors: dict[str, np.ndarray], base_gguf: Path) -> tuple[str, dict[str, np.ndarray]]:
    """(architecture, {gguf name: float32 array}) for every LoRA tensor, checked
    against the base model's shapes."""
    import gguf

    reader = gguf.GGUFReader(str(base_gguf))
    arch = _arch_of(reader)
    by_name = {v: k for k, v in gguf.MODEL_ARCH_NAMES.items()}
    if arch not in by_name:
        raise MapGPTError(f"gguf {gguf.__version__} does not know architecture {arch!r} of {base_gguf}")
    blocks = int(reader.fields[f"{arch}.block_count"].contents())
    name_map = gguf.get_tensor_name_map(by_name[arch], blocks)
    base_shapes = {t.name: tuple(int(x) for x in reversed(t.shape.tolist())) for t in reader.tensors}
    heads = int(reader.fields[f"{arch}.attention.head_count"].contents())
    kv_field = reader.fields.get(f"{arch}.attention.head_count_kv")
    kv_heads = int(kv_field.contents()) if kv_field is not None else heads
    out: dict[str, np.ndarray] = {}
    for key, value in sorted(tensors.items()):
        for part, suffix in ((".lora_A.weight", "lora_a"), (".lora_B.weight", "lora_b")):
            if key.endswith(part):
                module = key[: -len(part)]
                break
        else:
            raise MapGPTError(f"adapter tensor {key!r} is not a LoRA A or B matrix")
        hf_name = module.removeprefix("base_model.model.")
        base = name_map.get_name(hf_name + ".weight", try_suffixes=(".weight",))
        if base is None:
            raise MapGPTError(f"adapter tensor {key!r}: no GGUF name for {hf_name!r} in architecture {arch!r}")
        if base not in base_shapes:
            raise MapGPTError(f"adapter tensor {key!r}: the base GGUF {base_gguf} has no tensor {base!r}")
        array = value.astype(np.float32)
        if suffix == "lora_b" and arch in _PERMUTED_QK and hf_name.endswith(("q_proj", "k_proj")):
            array = _permute(array, heads if hf_name.endswith("q_proj") else kv_heads)
        out[f"{base}.{suffix}"] = array
    for name in [n for n in out if n.endswith(".lora_a")]:
        base = name[: -len(".lora_a")]
        a, b = out[name], out.get(base + ".lora_b")
        out_features, in_features = base_shapes[base]
        if b is None or a.shape[1] != in_features or b.shape[0] != out_features or a.shape[0] != b.shape[1]:
            raise MapGPTError(f"LoRA pair for {base}: A {a.shape}, B {None if b is None else b.shape} do not fit "
                              f"the base tensor ({out_features} x {in_features})")
    if config.get("r") and any(a.shape[0] != config["r"] for n, a in out.items() if n.endswith(".lora_a")):
        raise MapGPTError(f"adapter rank differs from adapter_config.json's r={config['r']}")
    return arch, out


def export_lora(adapter: Path, base_gguf: Path, output: Path, dtype: str = "f32") -> Path:
    """Write ``output`` (a LoRA GGUF for ``base_gguf``) from a peft adapter folder;
    ``dtype`` f16 halves the file."""
    if dtype not in ("f32", "f16"):
        raise MapGPTError(f"LoRA GGUF type {dtype!r}: f32 or f16")
    import gguf

    config, tensors = read_adapter(Path(adapter))
    if config.get("peft_type", "LORA") != "LORA":
        raise MapGPTError(f"{adapter}: a {config.get('peft_type')} adapter, not LoRA")
    if config.get("use_dora") or config.get("use_rslora"):
        raise MapGPTError(f"{adapter}: DoRA / rsLoRA adapters have no llama.cpp LoRA form")
    arch, pairs = gguf_pairs(config, tensors, Path(base_gguf))
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_suffix(output.suffix + ".part")
    writer = gguf.GGUFWriter(str(tmp), arch)
    writer.add_string("general.type", "adapter")
    writer.add_string("adapter.type", "lora")
    writer.add_float32("adapter.lora.alpha", float(config.get("lora_alpha", config.get("r", 1))))
    for name, array in pairs.items():
        writer.add_tensor(name, array.astype(np.float16) if dtype == "f16" else array)
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    tmp.replace(output)
    return output


def _unpermute(rows: np.ndarray, n_head: int) -> np.ndarray:
    return rows.reshape(n_head, rows.shape[0] // n_head // 2, 2, *rows.shape[1:]).swapaxes(1, 2).reshape(rows.shape)


def read_lora_gguf(model, path: Path) -> tuple[int, float, list[str], dict]:
    """A llama.cpp LoRA GGUF as peft sees it for ``model`` (a transformers causal
    LM): rank, alpha, the names of the linear layers it adapts, and its state dict
    (peft's key names): the inverse of ``export_lora``."""
    import gguf
    import torch

    reader = gguf.GGUFReader(str(path))
    kind = reader.fields.get("general.type")
    if kind is None or kind.contents() != "adapter":
        raise MapGPTError(f"{path} is not a LoRA adapter GGUF (general.type is not 'adapter')")
    arch = _arch_of(reader)
    by_name = {v: k for k, v in gguf.MODEL_ARCH_NAMES.items()}
    if arch not in by_name:
        raise MapGPTError(f"gguf {gguf.__version__} does not know architecture {arch!r} of {path}")
    config = model.config
    name_map = gguf.get_tensor_name_map(by_name[arch], config.num_hidden_layers)
    modules = {}
    for name, module in model.named_modules():
        if isinstance(module, torch.nn.Linear):
            base = name_map.get_name(name + ".weight", try_suffixes=(".weight",))
            if base is not None:
                modules[base] = name
    pairs: dict[str, dict[str, np.ndarray]] = {}
    for tensor in reader.tensors:
        base, _, suffix = tensor.name.rpartition(".")
        if suffix not in ("lora_a", "lora_b") or base not in modules:
            raise MapGPTError(f"{path}: tensor {tensor.name} matches no linear layer of this model ({arch})")
        pairs.setdefault(modules[base], {})[suffix] = np.array(tensor.data, dtype=np.float32)
    ranks = {p["lora_a"].shape[0] for p in pairs.values() if "lora_a" in p}
    if len(ranks) != 1 or any(len(p) != 2 for p in pairs.values()):
        raise MapGPTError(f"{path}: LoRA pairs incomplete or of several ranks ({sorted(ranks)})")
    heads = config.num_attention_heads
    kv_heads = getattr(config, "num_key_value_heads", None) or heads
    state = {}
    for name, p in pairs.items():
        b = p["lora_b"]
        if arch in _PERMUTED_QK and name.endswith(("q_proj", "k_proj")):
            b = _unpermute(b, heads if name.endswith("q_proj") else kv_heads)
        state[f"base_model.model.{name}.lora_A.weight"] = torch.from_numpy(p["lora_a"])
        state[f"base_model.model.{name}.lora_B.weight"] = torch.from_numpy(np.ascontiguousarray(b))
    alpha = float(reader.fields["adapter.lora.alpha"].contents())
    return ranks.pop(), alpha, sorted(pairs), state


def apply_lora_gguf(model, path: Path):
    """``model`` (a transformers causal LM) with a llama.cpp LoRA GGUF applied through
    peft and merged, so one adapter file serves both backends."""
    from peft import LoraConfig, get_peft_model, set_peft_model_state_dict

    rank, alpha, modules, state = read_lora_gguf(model, path)
    peft_model = get_peft_model(model, LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0,
                                                  target_modules=modules))
    result = set_peft_model_state_dict(peft_model, state)
    if getattr(result, "unexpected_keys", None):
        raise MapGPTError(f"{path}: peft did not take {', '.join(result.unexpected_keys[:3])}")
    merged = peft_model.merge_and_unload()
    merged.eval()
    return merged

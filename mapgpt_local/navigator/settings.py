"""What a training run's adapter depends on (``settings.json``): a resume must
match every field."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from ..errors import MapGPTError
from ..identity import file_digest, path_digest

LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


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
    warmup: int = 0  # steps over which the rate rises linearly to lr (learning_rate)
    rank: int = 8
    alpha: int = 16
    targets: tuple[str, ...] = LORA_TARGETS
    precision: str = "bfloat16"  # CPU autocast, or float32
    max_rows: int | None = None
    decision_weight: float = 1.0  # the loss weight of the choice's tokens (decision_spans), the rest 1
    prompt_gradient: bool = True  # False: only the answer tokens carry the gradient (loss.AnswerLoss)
    stop_weight: float = 1.0  # the loss weight of the rows where the expert stops (their every answer token)
    init_adapter: str | None = None  # the LoRA the training starts from (a peft folder or a LoRA GGUF), else peft's init
    init_sha256: str | None = None


REQUIRED_SETTINGS = ("data", "data_sha256", "model", "model_sha256")
# where the files were when the run started: their digests say what they are, so a
# run resumes from another checkout or data folder holding the same files
LOCATION_SETTINGS = ("data", "model", "init_adapter")


def learning_rate(lr: float, warmup: int, step: int) -> float:
    """The rate of the optimizer step after ``step`` steps: ``lr``, reached linearly
    over the first ``warmup`` steps. A run from ``init_adapter`` starts with a fresh
    optimizer, whose first Adam steps move every LoRA weight by about the full rate
    whatever its gradient's size: a warmup keeps them from shaking what the adapter
    had learnt."""
    return lr if step >= warmup else lr * (step + 1) / (warmup + 1)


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
        diff = sorted(k for k in set(mine) | set(theirs)
                      if k not in LOCATION_SETTINGS and mine.get(k) != theirs.get(k))
        if diff:
            raise MapGPTError(f"{output} holds a training run with other settings ({', '.join(diff)}): "
                              "use another --output, or the same settings to resume it")
    else:
        output.mkdir(parents=True, exist_ok=True)
        (output / "settings.json").write_text(json.dumps(mine, indent=2) + "\n")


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


def adapter_digest(path: Path) -> str:
    path = Path(path)
    return file_digest(path / "adapter_model.safetensors" if path.is_dir() else path)


def data_files(settings: TrainSettings | dict) -> list[Path]:
    """The data files of a training's settings (or its ``settings.json``), in order."""
    data = settings["data"] if isinstance(settings, dict) else settings.data
    return [Path(data)] if isinstance(data, str) else [Path(d) for d in data]

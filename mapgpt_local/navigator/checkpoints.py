"""A training run's checkpoint: the adapter, the optimizer and the loss history,
swapped in by renames so a kill at any moment leaves the last whole one."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .adapter import lora_state

CHECKPOINT = "checkpoint"


@dataclass
class History:
    steps: list[dict] = field(default_factory=list)
    validation: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    pieces: int = 0
    code: list[dict] = field(default_factory=list)  # each piece's code (provenance.record_code), in order


def write_checkpoint(output: Path, model, optimizer, step: int, history: History) -> None:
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


def read_checkpoint(output: Path):
    import torch

    folder = output / CHECKPOINT
    if not folder.exists() and (output / (CHECKPOINT + ".old")).exists():
        folder = output / (CHECKPOINT + ".old")  # killed between the two renames
    if not folder.exists():
        return None
    state = torch.load(folder / "state.pt", weights_only=True)
    history = History(**json.loads((folder / "history.json").read_text()))
    return state, history

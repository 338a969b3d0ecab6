"""The model registry (models/registry.json): names, sources, and availability."""

from __future__ import annotations

import importlib
import importlib.util
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ModelError
from ..resources import resource_dir


@dataclass(frozen=True)
class ModelSpec:
    name: str
    backend: str
    source: dict
    context_size: int = 4096
    chat_format: str = "auto"
    images: bool = False
    description: str = ""
    obtain: str = ""
    lora: str | None = None  # an adapter applied on top (llama-cpp: its GGUF; transformers: its peft folder)
    training: dict = field(default_factory=dict)  # how a trained adapter was made (the registry's record)

    @property
    def gguf(self) -> bool:
        return bool(self.source.get("gguf")) or str(self.source.get("path", "")).endswith(".gguf")

    def available(self) -> tuple[bool, str]:
        if self.backend == "transformers" and self.gguf:
            missing = [m for m in ("gguf", "accelerate") if importlib.util.find_spec(m) is None]
            if missing:
                return False, f"transformers needs {' and '.join(missing)} to load a GGUF"
        if "package" in self.source:
            if importlib.util.find_spec(self.source["package"]) is None:
                return False, f"package {self.source['package']} is not installed"
            return True, f"package {self.source['package']}"
        path = Path(self.source["path"]).expanduser()
        if not path.exists():
            return False, f"{path} does not exist"
        mmproj = self.source.get("mmproj")
        if mmproj and not Path(mmproj).expanduser().is_file():
            return False, f"projector {Path(mmproj).expanduser()} does not exist"
        return True, str(path)

    def locate(self) -> Path:
        """The model file or folder, assembling a packaged model on first use."""
        ok, why = self.available()
        if not ok:
            raise ModelError(f"model {self.name!r} is not available: {why}. To get it: {self.obtain or 'see models/README.md'}")
        if "package" in self.source and "file" in self.source:
            # a file shipped inside a package, found without importing it (its import may be heavy)
            folder = Path(importlib.util.find_spec(self.source["package"]).submodule_search_locations[0])
            path = folder / self.source["file"]
            if not path.is_file():
                raise ModelError(f"model {self.name!r}: package {self.source['package']} has no file {self.source['file']}")
            return path
        if "package" in self.source:
            module = importlib.import_module(self.source["package"])
            return Path(getattr(module, self.source.get("function", "assemble"))())
        return Path(self.source["path"]).expanduser()

    def lora_path(self) -> Path | None:
        if not self.lora:
            return None
        path = Path(self.lora).expanduser()
        if not path.exists():
            raise ModelError(f"model {self.name!r}: its adapter {path} does not exist")
        return path

    def trained_on(self) -> dict | str | None:
        """The observations its ``training`` record names (``None``: none, or not recorded)."""
        return (self.training or {}).get("observations") or None

    def mmproj(self) -> Path | None:
        value = self.source.get("mmproj")
        return Path(value).expanduser() if value else None


@dataclass
class ModelRegistry:
    models: dict[str, ModelSpec]
    defaults: dict[str, str] = field(default_factory=dict)  # what run uses, per backend
    bases: dict[str, str] = field(default_factory=dict)  # what train and export-lora start from, per backend
    source: Path | None = None

    @classmethod
    def load(cls, path: str | Path | None = None) -> "ModelRegistry":
        path = Path(path) if path else resource_dir("models") / "registry.json"
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise ModelError(f"model registry {path} does not exist") from None
        except json.JSONDecodeError as exc:
            raise ModelError(f"{path}: malformed JSON ({exc})") from None
        models = {}
        for i, entry in enumerate(raw.get("models", [])):
            if isinstance(entry, dict) and entry.get("lora") and not Path(entry["lora"]).expanduser().is_absolute():
                entry = {**entry, "lora": str(path.parent / entry["lora"])}  # relative to the registry file
            try:
                spec = ModelSpec(**entry)
            except TypeError as exc:
                raise ModelError(f"{path}: model entry {i}: {exc}") from None
            if spec.backend not in ("llama-cpp", "transformers"):
                raise ModelError(f"{path}: model {spec.name!r}: unknown backend {spec.backend!r}")
            if not ("path" in spec.source or "package" in spec.source):
                raise ModelError(f"{path}: model {spec.name!r}: source needs 'path' or 'package'")
            models[spec.name] = spec
        for key in ("defaults", "bases"):
            for backend, name in raw.get(key, {}).items():
                if name not in models:
                    raise ModelError(f"{path}: {key}: {backend} names {name!r}, which is not a model of the registry")
        return cls(models, raw.get("defaults", {}), raw.get("bases", {}), path)

    def resolve(self, name_or_path: str | None, backend: str) -> ModelSpec:
        """A registry entry by name, the backend's default, or an ad-hoc entry for a path."""
        if name_or_path is None:
            if backend not in self.defaults:
                raise ModelError(f"no default model for backend {backend!r} in {self.source}; pass --model")
            name_or_path = self.defaults[backend]
        if name_or_path in self.models:
            spec = self.models[name_or_path]
            if spec.backend != backend:
                raise ModelError(f"model {spec.name!r} is for backend {spec.backend!r}, not {backend!r}")
            return spec
        path = Path(name_or_path).expanduser()
        if path.exists():
            return ModelSpec(name=str(path), backend=backend, source={"path": str(path)})
        raise ModelError(f"unknown model {name_or_path!r}: not a registry name ({', '.join(self.models)}) and no such file")

    def resolve_base(self, name_or_path: str | None, backend: str) -> ModelSpec:
        """The model an adapter is trained on or exported for: a name, a path, or the
        backend's base (``bases``); never an entry that carries an adapter itself."""
        if name_or_path is None:
            if backend not in self.bases:
                raise ModelError(f"no base model for backend {backend!r} in {self.source}; name one "
                                 "(train --model, export-lora --base)")
            name_or_path = self.bases[backend]
        spec = self.resolve(name_or_path, backend)
        if spec.lora:
            raise ModelError(f"model {spec.name!r} carries an adapter ({spec.lora}): training and export start from "
                             f"its base model, e.g. {self.bases.get(backend, 'a GGUF path')!r}")
        return spec

    def name_of(self, backend: str, model: Path, lora: Path | None) -> str | None:
        """The registry entry that runs exactly ``model`` with ``lora`` (or with no
        adapter) on ``backend``, or None: a run names its model by it."""
        def same(a: Path | None, b: Path | None) -> bool:
            return (a is None) == (b is None) and (a is None or Path(a).resolve() == Path(b).resolve())

        for spec in self.models.values():
            if spec.backend == backend and not spec.mmproj() and spec.available()[0] \
                    and same(spec.locate(), model) and same(spec.lora_path(), lora):
                return spec.name
        return None

    def describe(self) -> list[str]:
        lines = [f"registry: {self.source}"]
        for spec in self.models.values():
            ok, why = spec.available()
            default = " (default)" if self.defaults.get(spec.backend) == spec.name else ""
            lines.append(f"{spec.name:<24} {spec.backend:<13} {'available' if ok else 'missing  '}  {spec.description}{default}")
            lines.append(f"{'':<24} {'':<13} {why}" + ("" if ok else f"; to get it: {spec.obtain}"))
        return lines

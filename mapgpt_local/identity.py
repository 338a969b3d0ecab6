"""A run's identity: everything its results depend on, as ``config.json`` holds it.
Paths in it are portable (``locations``): the digests say what the files held."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from .data.datasets import DataDir
from .locations import portable_path

# Run options that cannot change a result; every other option of `run` is part of
# the run's identity, so a new flag joins it without anyone remembering to add it.
NOT_IDENTITY = frozenset({"command", "output", "quiet", "fail_fast", "api_key", "request_timeout", "retries",
                          "parallel", "func"})


def file_digest(path: Path) -> str:
    """sha256 of a file's contents."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def folder_digests(folder: Path) -> dict[str, str]:
    return {p.name: file_digest(p) for p in sorted(Path(folder).iterdir()) if p.is_file()}


def template_digests(folder: Path) -> dict[str, str]:
    """Digests of a prompts/ or grammars/ folder's files but its README: a run reads
    the templates, and editing their documentation changes no result."""
    return {name: digest for name, digest in folder_digests(folder).items() if not name.upper().startswith("README")}


def path_digest(path: Path) -> str:
    """sha256 of a file, or of a folder's file digests (a model or adapter may be either)."""
    path = Path(path)
    if path.is_dir():
        return hashlib.sha256(json.dumps(folder_digests(path)).encode()).hexdigest()
    return file_digest(path)


def _resolved_model(args) -> tuple[Path | None, str | None]:
    """The model file (or folder) a run uses and a digest of its contents."""
    if args.agent != "mapgpt" or args.backend in ("rule", "scripted", "openai"):
        return None, None  # a server's model is named by --model and --base-url
    from .llm.registry import ModelRegistry

    path = ModelRegistry.load().resolve(args.model, backend=args.backend).locate()
    return path, path_digest(path)


def _registry_name(args, model: Path | None, lora: Path | None) -> str | None:
    """The registry entry that is exactly what the run loads (model and adapter), if any."""
    if model is None or args.mmproj:
        return None
    from .llm.registry import ModelRegistry

    return ModelRegistry.load().name_of(args.backend, model, lora)


def _resolved_lora(args) -> Path | None:
    """The adapter a run applies: ``--lora``, else its registry entry's."""
    if getattr(args, "lora", None):
        return Path(args.lora)
    if args.agent != "mapgpt" or args.backend in ("rule", "scripted", "openai"):
        return None
    from .llm.registry import ModelRegistry

    return ModelRegistry.load().resolve(args.model, backend=args.backend).lora_path()


def run_identity(args, data: DataDir, split: str, agent=None) -> dict:
    """Everything a run's results depend on: every option of ``run`` (but the few
    in ``NOT_IDENTITY``), the data and split, and the contents of the prompt and
    grammar files, the model, the projector, the script and the captions. A resume
    must match it key by key (``rundir.RunDir.check_identity``)."""
    from . import __version__
    from .provenance import code_version
    from .resources import resource_dir

    config = {k: (portable_path(v) if isinstance(v, Path) else v) for k, v in sorted(vars(args).items())
              if k not in NOT_IDENTITY}
    if args.model and Path(args.model).exists():  # a model given by path rather than by registry name
        config["model"] = portable_path(args.model)
    config.update(split=split, data_dir=portable_path(data.root), version=__version__, code=code_version())
    config["data_files"] = {f"{d}/{d}_{s}.json": file_digest(data.root / d / f"{d}_{s}.json")
                            for d in ("R2R", "REVERIE") for s in split.split(",")
                            if (data.root / d / f"{d}_{s}.json").is_file()}
    if args.dataset in ("reverie", "demo") or args.agent == "mapgpt":
        config["bboxes"] = file_digest(data.bboxes_file) if data.bboxes_file.is_file() else None
    if args.agent == "mapgpt":
        config["prompt_files"] = template_digests(args.prompts or resource_dir("prompts"))
        config["completion_layout"] = file_digest(resource_dir("prompts") / "completion_layout.txt")
        config["grammar_files"] = template_digests(args.grammars or resource_dir("grammars"))
        captions = args.captions or data.root / "captions.json"
        config["captions_file"] = file_digest(captions) if Path(captions).is_file() else None
        model, config["model_digest"] = _resolved_model(args)
        config["model_path"] = portable_path(model)
        config["mmproj_digest"] = file_digest(args.mmproj) if args.mmproj else None
        lora = _resolved_lora(args)
        config["lora_path"] = portable_path(lora)
        config["model_name"] = _registry_name(args, model, lora)
        config["lora_digest"] = path_digest(lora) if lora else None
        config["script_digest"] = file_digest(args.script) if args.script else None
        if agent is not None:
            config["context_size"] = agent.backend.context_size
            config.update(agent.backend.identity())
    return json.loads(json.dumps(config))  # as config.json will read back (tuples become lists)

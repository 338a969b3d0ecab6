import json
from pathlib import Path

import pytest

from mapgpt_local.cli import main
from mapgpt_local.errors import ModelError
from mapgpt_local.llm.registry import ModelRegistry


def test_shipped_registry_resolves_defaults_and_names():
    reg = ModelRegistry.load()
    assert reg.resolve(None, "llama-cpp").name == "gemma3-270m-nav" and reg.resolve(None, "llama-cpp").lora_path().is_file()
    assert reg.resolve(None, "transformers").name == "gemma3-270m-nav-hf"
    spec = reg.resolve("gemma3-270m-hf", "transformers")
    assert spec.gguf and spec.backend == "transformers"
    with pytest.raises(ModelError, match="is for backend 'llama-cpp', not 'transformers'"):
        reg.resolve("gemma3-270m", "transformers")
    with pytest.raises(ModelError, match="unknown model 'zzz'"):
        reg.resolve("zzz", "llama-cpp")


def test_training_starts_from_a_base_never_from_an_adapter(tmp_path):
    reg = ModelRegistry.load()
    assert reg.resolve_base(None, "transformers").name == "gemma3-270m-hf"
    assert reg.resolve_base(None, "llama-cpp").name == "gemma3-270m" and not reg.resolve_base(None, "llama-cpp").lora
    with pytest.raises(ModelError, match="'gemma3-270m-nav-hf' carries an adapter .*'gemma3-270m-hf'"):
        reg.resolve_base("gemma3-270m-nav-hf", "transformers")
    path = tmp_path / "reg.json"
    path.write_text(json.dumps({"models": [{"name": "a", "backend": "llama-cpp", "source": {"path": "a.gguf"}}],
                                "bases": {"llama-cpp": "b"}}))
    with pytest.raises(ModelError, match="bases: llama-cpp names 'b', which is not a model of the registry"):
        ModelRegistry.load(path)


def test_paths_resolve_to_ad_hoc_entries(tmp_path):
    model = tmp_path / "m.gguf"
    model.write_bytes(b"GGUF")
    spec = ModelRegistry.load().resolve(str(model), "llama-cpp")
    assert spec.locate() == model and spec.gguf


def test_missing_user_model_says_how_to_get_it(tmp_path):
    path = tmp_path / "reg.json"
    path.write_text(json.dumps({"models": [{"name": "big", "backend": "llama-cpp", "source": {"path": str(tmp_path / "big.gguf")},
                                            "obtain": "copy big.gguf there"}]}))
    reg = ModelRegistry.load(path)
    ok, why = reg.models["big"].available()
    assert not ok and "does not exist" in why
    with pytest.raises(ModelError, match="To get it: copy big.gguf there"):
        reg.models["big"].locate()


def test_malformed_registry_entries(tmp_path):
    path = tmp_path / "reg.json"
    path.write_text(json.dumps({"models": [{"name": "x", "backend": "vllm", "source": {"path": "p"}}]}))
    with pytest.raises(ModelError, match="unknown backend 'vllm'"):
        ModelRegistry.load(path)
    path.write_text(json.dumps({"models": [{"name": "x", "backend": "llama-cpp", "source": {}, "colour": 1}]}))
    with pytest.raises(ModelError, match="model entry 0"):
        ModelRegistry.load(path)


def test_models_command_lists_availability(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "gemma3-270m" in out and "(default)" in out
    assert "missing" in out and "to get it:" in out  # the example user-provided entries


def test_the_llama_cpp_requirement_is_the_version_gate():
    import tomllib

    from mapgpt_local.llm.llama_cpp.capi import REQUIREMENT, TESTED_VERSIONS, accepted

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    pins = [d for extra in project["optional-dependencies"].values() for d in extra if d.startswith("llama-cpp-python")]
    assert pins and all(d.replace("[server]", "") == REQUIREMENT for d in pins)
    assert all(accepted(v) for v in TESTED_VERSIONS)
    assert not accepted("0.3.35") and not accepted("0.4.0") and accepted("0.3.99")


def test_every_shipped_adapter_is_in_models_with_its_training_record():
    """An entry naming a LoRA finds it in models/, beside the training.json that
    ship_navigator wrote for that very file (its sha256), and the entry's training
    record is that file's."""
    from mapgpt_local.identity import file_digest

    shipped = [spec for spec in ModelRegistry.load().models.values() if spec.lora]
    assert {"gemma3-270m-nav", "gemma3-270m-nav-nomap"} <= {spec.name for spec in shipped}
    for spec in shipped:
        path = spec.lora_path()
        assert path.is_file(), spec.name
        record = json.loads((path.parent / "training.json").read_text())
        assert record["adapter_gguf_sha256"] == file_digest(path), spec.name
        assert "train_command" in spec.training, spec.name
        assert spec.training == {k: record[k] for k in spec.training}, spec.name

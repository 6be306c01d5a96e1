"""Experiments as files: every file in configs/ builds, keys each network exactly as its module
reads it, reproduces the shipped bundle's configs, and takes `--config.KEY=VALUE` overrides."""

import subprocess
import sys

import pytest

import configs as experiments
from train import configs
from vlp_jax import bundle, registry


@pytest.mark.parametrize("name", experiments.names())
def test_every_experiment_builds_and_keys_each_network_as_its_module_reads_it(name):
    exp = experiments.load(name)
    assert exp.name == name and exp.hardware and exp.command
    assert set(exp.models) == set(registry.MODEL_NAMES)
    for model in registry.MODEL_NAMES:
        net = exp.models[model].model
        spec, keys = registry.get(model), set(experiments.flat_keys(net))
        assert spec.required_keys(net) <= keys <= spec.required_keys(net) | set(spec.optional_keys)
        c = configs.get_config(model, name)
        assert c.num_steps >= 1 and c.eval_every >= 1 and c.data.path == f"data/{name}"
    assert {"train_episodes", "validation_episodes", "backend", "max_steps"} <= set(exp.data)


@pytest.mark.parametrize("name", ["cpu", "aloha_cpu"])
def test_the_config_file_reproduces_the_shipped_bundle(name):
    """bundles/cpu was trained before the configs became files, bundles/aloha_cpu after: their
    saved network configs are what configs/<name>.py builds (the tokenizer sets the vocabulary
    sizes; the policies' trainer measures their auxiliary targets' statistics)."""
    for model in ("video", "vlm", "goal_policy", "inverse", "lang_policy", "lang_policy_short"):
        saved = bundle.load_model(f"bundles/{name}", model).config.to_dict()
        code = experiments.network(name, model).to_dict()
        if model == "video":
            saved["text"].pop("vocab_size"), code["text"].pop("vocab_size")
        else:
            saved.pop("vocab_size"), code.pop("vocab_size")
            # Measured by the trainer on the training split, not written in the config file.
            saved.pop("aux_mean", None), saved.pop("aux_std", None)
            if code.get("chunk") == 1:  # what a config without `chunk` (trained before it) means
                saved.setdefault("chunk", 1)
        assert saved == code, model


def test_overrides_keep_types_and_name_unknown_keys():
    c = configs.get_config(
        "video", "tiny",
        ["num_steps=7", "lr=1", "model.dit.patch=[2, 8]", "model.cross_attention=False",
         "data.path=elsewhere", "model.dtype=bfloat16"],
    )
    assert c.num_steps == 7 and c.lr == 1.0 and isinstance(c.lr, float)
    assert c.model.dit.patch == (2, 8) and c.model.cross_attention is False
    assert c.data.path == "elsewhere" and c.model.dtype == "bfloat16"
    with pytest.raises(ValueError, match="no key 'model.depth'.*model.dit.depth"):
        configs.get_config("video", "tiny", ["model.depth=3"])
    with pytest.raises(ValueError, match="expected a int like 20, got 0.5"):
        configs.get_config("video", "tiny", ["num_steps=0.5"])
    with pytest.raises(ValueError, match="expected a bool"):
        configs.get_config("video", "tiny", ["model.cross_attention=1"])
    with pytest.raises(ValueError, match="unknown config 'huge'; expected one of .*tiny"):
        configs.get_config("video", "huge")


def test_split_overrides_takes_both_spellings_out_of_argv():
    argv = ["--model", "vlm", "--config", "tiny", "--config.num_steps=3", "--config.lr", "0.1"]
    rest, overrides = experiments.split_overrides(argv)
    assert rest == ["--model", "vlm", "--config", "tiny"]
    assert overrides == ["num_steps=3", "lr=0.1"]
    with pytest.raises(ValueError, match="needs a value"):
        experiments.split_overrides(["--config.lr"])


def test_a_config_file_outside_the_folder_is_an_experiment(tmp_path):
    path = tmp_path / "mine.py"
    path.write_text(
        "from configs import tiny\n\n"
        "def get_config():\n"
        "    c = tiny.get_config()\n"
        "    c.models.vlm.num_steps = 3\n"
        "    return c\n"
    )
    assert configs.get_config("vlm", str(path)).num_steps == 3
    with pytest.raises(ValueError, match="no experiment config file"):
        experiments.load(str(tmp_path / "absent.py"))


def test_a_bad_override_on_the_command_line_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "envs.generate", "--config", "tiny", "--out", str(tmp_path / "d"),
         "--config.train_episode=3"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert "no key 'train_episode'" in last and "train_episodes" in last
    assert not (tmp_path / "d").exists()

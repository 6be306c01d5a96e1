"""Experiments as files: one `configs/<name>.py` per experiment, each with `get_config()`.

    python -m train --config cpu --model video --workdir workdirs/cpu
    python -m train --config configs/cpu.py --model video --config.num_steps=10
    python -m envs.generate --config cpu --config.train_episodes=50

An experiment file returns one `ml_collections.ConfigDict` with the sections every command reads:

  name, hardware, command   what it is, what it ran on, how to run it
  data                      the dataset `python -m envs.generate` writes (`data/<name>`)
  frame_stride              control steps between consecutive frames of a clip
  models.<model>            each trainable model of `vlp_jax.registry`: loop keys (num_steps,
                            batch_size, lr, ...), `model` (the network's own config) and `eval`
  plan                      planner settings of `python -m plan` and the demo at this size
  tables                    the evaluation budget of `make eval` (absent where none is set)

`--config NAME` takes a file's name (`cpu`) or a path to any such file. Each command reads the
section it runs (train: one model's config, as `train.configs.get_config` builds it; envs.generate:
`data`; plan: `plan`; eval: `tables`) and `--config.KEY=VALUE` overrides a key of that section;
`KEY` is dotted (`--config.model.width=64`), `VALUE` is parsed as a Python literal where it is one
(`3e-4`, `(24, 40)`, `True`) and must keep the key's type. An unknown key is an error that names the
keys the section has.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import sys

import ml_collections

HERE = os.path.dirname(os.path.abspath(__file__))
PREFIX = "--config."


def names() -> tuple[str, ...]:
    """The experiment files in this folder, by name."""
    return tuple(
        sorted(
            f[:-3]
            for f in os.listdir(HERE)
            if f.endswith(".py") and not f.startswith("_") and f != "common.py"
        )
    )


def path_of(spec: str) -> str:
    """The file of experiment `spec`: a name of this folder (`cpu`) or a path to a .py file."""
    if spec.endswith(".py") or os.sep in spec:
        if not os.path.isfile(spec):
            raise ValueError(f"no experiment config file at {spec!r}")
        return spec
    path = os.path.join(HERE, f"{spec}.py")
    if not os.path.isfile(path):
        raise ValueError(f"unknown config {spec!r}; expected one of {', '.join(names())} "
                         f"or a path to a config file")
    return path


def load(spec: str) -> ml_collections.ConfigDict:
    """The experiment `spec` (a name or a file path) as its `get_config()` returns it."""
    path = path_of(spec)
    module_spec = importlib.util.spec_from_file_location(
        f"configs._loaded_{os.path.basename(path)[:-3]}", path
    )
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"config file {path} has no get_config()")
    config = module.get_config()
    for key in ("name", "data", "models"):
        if key not in config:
            raise ValueError(f"config file {path} lacks the section {key!r}")
    return config


def split_overrides(argv: list[str] | None) -> tuple[list[str], list[str]]:
    """(argv without the overrides, ["KEY=VALUE", ...]) from `--config.KEY=VALUE` or
    `--config.KEY VALUE` arguments, so argparse sees only its own flags; argv None is the
    process's command line (sys.argv[1:])."""
    argv = sys.argv[1:] if argv is None else list(argv)
    rest, overrides, i = [], [], 0
    while i < len(argv):
        arg = argv[i]
        if arg.startswith(PREFIX):
            body = arg[len(PREFIX):]
            if "=" not in body:
                if i + 1 >= len(argv):
                    raise ValueError(f"{arg} needs a value: {arg}=VALUE")
                body, i = f"{body}={argv[i + 1]}", i + 1
            overrides.append(body)
        else:
            rest.append(arg)
        i += 1
    return rest, overrides


def _parse(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare word: a string


def _coerce(key: str, old, new):
    """`new` with the type of the value it replaces (an int may stand for a float, a list for a
    tuple); None replaces and is replaced by anything."""
    if old is None or new is None:
        return new
    if isinstance(old, bool) != isinstance(new, bool):
        pass
    elif isinstance(old, float) and isinstance(new, int):
        return float(new)
    elif isinstance(old, (tuple, list)) and isinstance(new, (tuple, list)):
        return type(old)(new)
    elif isinstance(new, type(old)):
        return new
    raise ValueError(f"--config.{key}: expected a {type(old).__name__} like {old!r}, got {new!r}")


def flat_keys(config, prefix: str = "") -> list[str]:
    out = []
    for k, v in config.items():
        if isinstance(v, (ml_collections.ConfigDict, dict)):
            out += flat_keys(v, f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}")
    return out


def has_key(config, key: str) -> bool:
    node = config
    for part in key.split("."):
        if not isinstance(node, (ml_collections.ConfigDict, dict)) or part not in node:
            return False
        node = node[part]
    return True


def override(config: ml_collections.ConfigDict, overrides, section: str = "config"):
    """Sets each "KEY=VALUE" of `overrides` in `config` (in place; returned), keeping types."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not KEY=VALUE")
        key, text = item.split("=", 1)
        if not has_key(config, key):
            raise ValueError(
                f"--config.{key}: the {section} has no key {key!r}; it has "
                f"{', '.join(flat_keys(config))}"
            )
        *parents, leaf = key.split(".")
        node = config
        for part in parents:
            node = node[part]
        with node.ignore_type():
            node[leaf] = _coerce(key, node[leaf], _parse(text))
    return config


def add_argument(parser, default: str | None = None, help_extra: str = "") -> None:
    """`--config NAME|PATH` on an argparse parser (the `--config.KEY=VALUE` overrides are taken
    out of argv first with `split_overrides`)."""
    parser.add_argument(
        "--config",
        default=default,
        required=default is None,
        metavar="NAME|PATH",
        help=f"experiment config: one of {', '.join(names())} or a config file; "
        f"--config.KEY=VALUE overrides a key{help_extra}",
    )


def network(spec: str, model: str) -> ml_collections.ConfigDict:
    """The network config of registry model `model` in experiment `spec` (`"superres"`: the video
    model's super-resolution stage), a fresh copy."""
    config = load(spec)
    if model == "superres":
        if "superres" not in config:
            raise ValueError(f"experiment {config.name!r} has no super-resolution stage")
        return config.superres
    if model not in config.models:
        raise ValueError(f"experiment {config.name!r} has no model {model!r}; it has "
                         f"{', '.join(config.models)}")
    return config.models[model].model


def section(spec: str, key: str, overrides=()) -> ml_collections.ConfigDict | None:
    """Section `key` of experiment `spec` with "KEY=VALUE" `overrides` applied; None when `spec`
    is empty (a command run without --config, where overrides are an error). Raises ValueError
    for an experiment without that section, naming the experiments that have it."""
    if not spec:
        if overrides:
            raise ValueError("--config.KEY=VALUE overrides need --config")
        return None
    config = load(spec)
    if key not in config:
        have = [n for n in names() if key in load(n)]
        raise ValueError(f"config {config.name!r} has no {key!r} section; these have one: "
                         f"{', '.join(have)}")
    return override(config[key], overrides, section=f"{key} section of {config.name!r}")

"""Which installed distributions the GPU path really loads, and which of them the GPU image lacks.

    python scripts/gpu_imports.py modules envs.tabletop.bench train.__main__  # import, report
    python scripts/gpu_imports.py -m train --model all ...              # run like `python -m`,
                                       # appending what was loaded to $VLP_IMPORT_LOG (JSON lines)
    python scripts/gpu_imports.py requirements [LOG ...]    # name==version to fetch: what the
                                       # entry points load on import, plus what LOGs recorded

A loaded module is attributed to the distribution whose installed file list (RECORD) holds its
file, so namespace packages (`google.protobuf` next to `google.cloud`) are told apart; the
project's own modules and the standard library belong to none. `requirements` drops what the GPU
image has (scripts/gpu_image_packages.txt, its pip list) and the CUDA stack (jax, jaxlib, numpy,
...), and pins mujoco to the version mujoco-mjx was built for: mujoco 4 splits into
mujoco-core and mujoco-studio, which a mujoco 3.x wheel holds in one.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import importlib
import importlib.abc
import importlib.metadata as md
import json
import os
import re
import runpy
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
IMAGE = os.path.join(HERE, "gpu_image_packages.txt")
# The GPU image's CUDA builds of these stay in charge, whatever this machine has.
ACCELERATOR_STACK = {"jax", "jaxlib", "numpy", "scipy", "ml-dtypes", "opt-einsum"}
MUJOCO_PARTS = {"mujoco", "mujoco-core", "mujoco-studio"}
# Imported inside try/except by a dependency and absent from the GPU image: blocked while measuring,
# as on that machine, so that what they would drag in (google-auth, grpcio-status, cryptography,
# ...) is not counted.
OPTIONAL_IMPORTS = {
    "google.cloud.storage": "tensorboardX.record_writer, for gs:// log directories",
}
# The modules every GPU stage starts from (scripts/gpu_runbook.sh runs these).
GPU_ENTRY_POINTS = (
    "envs.tabletop.bench",
    "envs.generate",
    "envs.tabletop.measure_expert",
    "train.__main__",
    "train.export",
    "plan.bench",
    "plan.__main__",
    "eval.__main__",
    "eval.tabletop",
)


def entry_points() -> tuple[str, ...]:
    """GPU_ENTRY_POINTS and the trainers `python -m train` imports when it trains (the models'
    `trainer` in vlp_jax.registry). The project must be importable (sys.path)."""
    from vlp_jax import registry

    trainers = (m.trainer for m in registry.MODELS.values())
    return tuple(dict.fromkeys((*GPU_ENTRY_POINTS, *trainers)))


class _Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == m or name.startswith(m + ".") for m in OPTIONAL_IMPORTS):
            raise ModuleNotFoundError(f"{name} is blocked while measuring", name=name)
        return None


def block_optional_imports() -> None:
    sys.meta_path.insert(0, _Blocker())


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@functools.cache
def _file_owner() -> dict[str, str]:
    """Absolute path of every installed .py/.so file -> its distribution's name."""
    owner = {}
    for dist in md.distributions():
        name = dist.metadata["Name"]
        for f in dist.files or ():
            if f.suffix in (".py", ".so", ".pyc") or ".so." in f.name:
                owner[os.path.realpath(dist.locate_file(f))] = name
    return owner


def loaded_distributions() -> dict[str, str]:
    """{distribution: version} of every distribution a module of this process came from."""
    owner = _file_owner()
    names = set()
    for module in list(sys.modules.values()):
        file = getattr(module, "__file__", None)
        if file and (name := owner.get(os.path.realpath(file))):
            names.add(name)
    return {n: md.version(n) for n in sorted(names, key=canonical)}


def image_packages(path: str = IMAGE) -> dict[str, str]:
    with open(path) as f:
        pairs = [line.strip().split("==", 1) for line in f if "==" in line]
    return {canonical(n): v for n, v in pairs}


def requirements(loaded: dict[str, str], image: dict[str, str]) -> list[str]:
    """`name==version` for every loaded distribution the image lacks, mujoco pinned to
    mujoco-mjx's version."""
    out = []
    for name, version in sorted(loaded.items(), key=lambda kv: canonical(kv[0])):
        key = canonical(name)
        if key in image or key in ACCELERATOR_STACK or key in MUJOCO_PARTS or key == "vlp-jax":
            continue
        out.append(f"{name}=={version}")
    if MUJOCO_PARTS & {canonical(n) for n in loaded}:
        mjx = next((v for n, v in loaded.items() if canonical(n) == "mujoco-mjx"), None)
        out.append(f"mujoco=={mjx or loaded.get('mujoco') or md.version('mujoco')}")
    return out


def _log_at_exit(module: str, argv: list[str]) -> None:
    log = os.environ.get("VLP_IMPORT_LOG")
    if not log:
        return

    def write():
        row = {"module": module, "argv": argv, "distributions": loaded_distributions()}
        with open(log, "a") as f:
            f.write(json.dumps(row) + "\n")

    atexit.register(write)


def main(argv: list[str]) -> None:
    block_optional_imports()
    if argv[:1] == ["-m"] and len(argv) > 1:
        module, args = argv[1], argv[2:]
        _log_at_exit(module, args)
        sys.argv = [module, *args]
        sys.path.insert(0, os.getcwd())
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    elif argv[:1] == ["modules"]:
        sys.path.insert(0, os.getcwd())
        report = {}
        for module in argv[1:] or entry_points():
            with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints on import
                importlib.import_module(module)
            report[module] = sorted(loaded_distributions(), key=canonical)
        print(json.dumps(report, indent=1))
    elif argv[:1] == ["requirements"]:
        sys.path.insert(0, os.getcwd())
        with contextlib.redirect_stdout(sys.stderr):
            for module in entry_points():
                importlib.import_module(module)
        loaded = loaded_distributions()
        for path in argv[1:]:
            with open(path) as f:
                for line in f:
                    if line.strip().startswith("{"):
                        loaded |= json.loads(line)["distributions"]
        print("\n".join(requirements(loaded, image_packages())))
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])

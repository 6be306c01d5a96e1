"""MuJoCo/MJX worlds, one package per scene (`envs/tabletop/`, `envs/aloha/`, the same file names in
both: constants, env, tasks, expert, render, episodes, ...), behind one registry: `envs.get(name)`
gives a `Scene`, which says what the layers above would otherwise decide by a scene's name or its
frame channels. Shared here: the environment interfaces (`envs.base`: the Brax-style `Env` and the
batch-env contract every scene implements), the physics engines (`envs.physics`) and the dataset
generator (`python -m envs.generate`), which takes the scene from the experiment.

The registry needs no simulator: a `Scene`'s callables import MuJoCo when they are called.
"""

import contextlib
import io

# mujoco.mjx prints "Failed to import warp" to stdout whenever its optional Warp backend is
# absent. envs never uses Warp, and the line reads like a real problem; importing mjx here,
# before any submodule does, keeps it quiet.
with contextlib.redirect_stdout(io.StringIO()):
    try:
        import mujoco.mjx  # noqa: F401
    except ImportError:  # the registry alone; a scene's simulator fails where it is needed
        pass

import dataclasses
import importlib

import numpy as np


@dataclasses.dataclass(frozen=True)
class Scene:
    """What the layers above ask of a scene instead of comparing its name or its frame channels.

    name           an experiment's `data.domain`, and its package `envs/<name>/`
    title          a phrase for people
    data_domain    the `vlp_jax.data.Domain` name its datasets record
    channels       frame channels, 3 per camera view (the views concatenated on channels)
    action_size    length of one control action
    evaluator      the module that evaluates its experiments (`python -m eval` hands them to it)
    block_probe    whether `eval.judge.StateProbe` (which reads the tabletop's blocks) reads it
    default_goal   the goal `make plan` and `python -m plan` plan for when none is given

    The methods are the scene package's functions of the same names, imported on first call, so
    `envs.get(name)` loads no simulator.
    """

    name: str
    title: str
    data_domain: str
    channels: int
    action_size: int
    evaluator: str
    block_probe: bool
    default_goal: str

    def _package(self):
        return importlib.import_module(f"envs.{self.name}")

    def domain(self):
        """Its `vlp_jax.data.Domain`: what one step of its datasets holds."""
        return self._package().domain()

    def texts(self) -> list[str]:
        """Every goal and instruction text the scene produces."""
        return self._package().texts()

    def first_frame(self, seed: int, image_shape=None) -> np.ndarray:
        """uint8 [H, W, channels]: the observation of a fresh reset with `seed`."""
        return self._package().first_frame(seed, image_shape)

    def batch_env(self, num_envs: int, image_shape=None, supersample=None, **options):
        """An `envs.base.BatchEnv` of `num_envs` worlds (`options`: the scene's own)."""
        return self._package().batch_env(num_envs, image_shape, supersample, **options)


# The registry: one row a scene.
_REGISTRY = {
    "tabletop": Scene(
        "tabletop", "Language Table-style block pushing", "tabletop", channels=3, action_size=2,
        evaluator="eval.tabletop", block_probe=True, default_goal="group the blocks by color",
    ),
    "aloha": Scene(
        "aloha", "bimanual ALOHA-style kitchen stacking", "aloha_kitchen", channels=12,
        action_size=14, evaluator="eval.aloha", block_probe=False,
        default_goal="stack the bowls, then put the cups in the bowls and the utensils in the cups",
    ),
}  # fmt: skip
SCENES = tuple(_REGISTRY)


def get(name: str) -> Scene:
    """The scene an experiment's `data.domain` names; ValueError naming the known ones."""
    if name not in _REGISTRY:
        raise ValueError(f"no scene {name!r}; known scenes: {', '.join(SCENES)}")
    return _REGISTRY[name]


def all_scenes() -> list[Scene]:
    return [get(name) for name in SCENES]


def of_data_domain(domain_name: str) -> Scene | None:
    """The scene whose datasets record the `vlp_jax.data.Domain` named `domain_name`; None for a
    domain no scene owns (a dataset written by hand, as the tests write some)."""
    return next((s for s in all_scenes() if s.data_domain == domain_name), None)


def of_channels(channels: int) -> Scene:
    """The scene whose frames have `channels` channels (a bundle records only its networks)."""
    for scene in all_scenes():
        if scene.channels == channels:
            return scene
    known = ", ".join(f"{s.name} {s.channels}" for s in all_scenes())
    raise ValueError(f"no scene has {channels}-channel frames; known: {known}")


def from_argv(argv: list[str]) -> tuple[Scene, list[str]]:
    """(the scene a command line names, the command line without --scene): --scene NAME, else
    the scene of --config's experiment (its data.domain), else the tabletop."""
    import argparse

    import configs as experiments

    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--scene")
    p.add_argument("--config", default="")
    known, _ = p.parse_known_args([a for a in argv if not a.startswith("--config.")])
    if known.scene is None:
        name = experiments.load(known.config).data.domain if known.config else "tabletop"
    else:
        name = known.scene
    rest, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--scene":
            skip = True
        elif not a.startswith("--scene="):
            rest.append(a)
    return get(name), rest


def run_scene_command(command: str, argv: list[str] | None = None):
    """`python -m envs.<command>`: the scene's own `envs.<scene>.<command>.main` (see
    `from_argv` for which scene)."""
    import sys

    scene, rest = from_argv(list(sys.argv[1:] if argv is None else argv))
    return importlib.import_module(f"envs.{scene.name}.{command}").main(rest)

"""Plan from one image and a goal; writes plan.gif, tree.png and plan.json to --out.

python -m plan --bundle DIR --image start.png --goal "put the blocks in a line" --out out/
python -m plan --bundle DIR --reset-seed 0 --goal "..." --out out/ --beams 2 --horizon 8
python -m plan --stand-in --reset-seed 0 --goal "push the block to 7" --out out/   (no models)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import jax
import numpy as np
from PIL import Image

import configs as experiments
from plan import viz
from plan.config import (
    SETTINGS,
    PlanConfig,
    add_plan_flags,
    describe,
    for_bundle,
    plan_from_flags,
    setting,
)
from plan.search import plan
from vlp_jax import checks, errors
from vlp_jax.text import Tokenizer


def _load_bundle(args):
    if args.stand_in:
        from plan import stand_in

        return stand_in.line_bundle(clip_len=4)
    from vlp_jax import bundle as bundle_module

    if not hasattr(bundle_module, "load"):
        sys.exit(
            "vlp_jax.bundle.load is not available yet: cannot read a bundle directory "
            "(use --stand-in to plan with the stand-in models)"
        )
    return bundle_module.load(args.bundle)


def _scene(args, channels: int):
    """The scene of --config's experiment, else the one whose frames the bundle takes."""
    import envs

    if args.config:
        return envs.get(experiments.load(args.config).data.domain)
    return envs.of_channels(channels)


def _first_image(args, image_shape, channels: int = 3) -> np.ndarray:
    """uint8 [h, w, channels] from --image (resized to the bundle's image_shape; 3 channels only)
    or a reset of the bundle's scene (`envs.Scene.first_frame`: the tabletop's one view, the
    kitchen's four on channels)."""
    h, w = image_shape
    if args.image:
        if channels != 3:
            raise ValueError(f"--image gives one RGB view; this bundle plans on {channels} "
                             f"channels ({channels // 3} views): use --reset-seed")
        image = Image.open(args.image).convert("RGB")
        if image.size != (w, h):
            print(f"resizing {args.image} from {image.size[0]}x{image.size[1]} to {w}x{h}")
            image = image.resize((w, h), Image.BILINEAR)
        return np.asarray(image, np.uint8)
    if args.stand_in:
        from plan import stand_in

        position = np.random.default_rng(args.reset_seed).uniform(0.0, 1.0)
        return np.asarray(stand_in.render(position, image_shape) * 255 + 0.5).astype(np.uint8)
    try:
        scene = _scene(args, channels)
        return scene.first_frame(args.reset_seed, tuple(image_shape))
    except ImportError as error:
        sys.exit(f"--reset-seed needs the scene's simulator, which is not importable ({error})")


def goal_notes(bundle, goal: str) -> list[str]:
    """One line per way the planner's reading of `goal` differs from what the user wrote."""
    if not isinstance(bundle.tokenizer, Tokenizer):
        return []  # the stand-ins read goals their own way
    unknown, cut = bundle.tokenizer.lost_words(goal, bundle.goal_len)
    notes = []
    if unknown:
        notes.append(
            f"note: the models never saw the goal words {unknown}; they read them as <unk>"
        )
    if cut:
        notes.append(
            f"note: the models read the first {bundle.goal_len - 2} words of the goal; "
            f"{' '.join(cut)!r} is cut"
        )
    return notes


def _summary(p, goal: str, config: PlanConfig) -> dict:
    return {
        "goal": goal,
        "config": dataclasses.asdict(config),
        "text": p.text[0],
        "values": [float(v) for v in p.values[0]],
        "initial_value": float(p.initial_values[0]),
        "best_beam": int(p.best_beam[0]),
        "path_beam": p.path_beam[0].tolist(),
        "path_candidate": p.path_candidate[0].tolist(),
        "tree": {
            "actions": p.tree_actions[0].tolist(),  # [H][B][A]
            "values": np.where(
                np.isnan(p.tree_values[0]), None, p.tree_values[0]
            ).tolist(),  # [H][B][A][D]
            "discarded": p.tree_discarded[0].tolist(),
            "forced": p.tree_forced[0].tolist(),
            "beam_choice": p.beam_choice[0].tolist(),
            "replaced": p.replaced[0].tolist(),
        },
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m plan", description=__doc__.splitlines()[0])
    models = parser.add_mutually_exclusive_group(required=True)
    models.add_argument("--bundle", help="directory of a trained bundle (vlp_jax.bundle.load)")
    models.add_argument(
        "--stand-in", action="store_true", help="plan with the line-world stand-ins"
    )
    start = parser.add_mutually_exclusive_group(required=True)
    start.add_argument("--image", help="PNG of the first frame")
    start.add_argument(
        "--reset-seed", type=checks.seed, help="take the first frame from an environment reset"
    )
    parser.add_argument(
        "--goal", help="the long-horizon language goal (default: the scene's, envs.Scene)"
    )
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument(
        "--setting",
        choices=tuple(SETTINGS),
        default="video_plans",
        help="the paper's named setting the flags below override (default video_plans)",
    )
    experiments.add_argument(
        parser, default="", help_extra=" of its `plan` section, the search the flags below override"
    )
    add_plan_flags(parser)
    parser.add_argument("--no-value", action="store_true", help="VLP without the value function")
    parser.add_argument("--seed", type=checks.seed, default=0, help="planner rng seed")
    rest, overrides = experiments.split_overrides(argv)
    args = parser.parse_args(rest)

    search = experiments.section(args.config, "plan", overrides)
    search = {} if search is None else search.to_dict()
    base = setting(args.setting, use_value=not args.no_value, **search)
    bundle = _load_bundle(args)
    config = for_bundle(plan_from_flags(args, base), bundle)
    print(f"planner: {describe(args.setting, config, bundle)}")
    if args.goal is None:
        if args.stand_in:
            parser.error("--goal is required with --stand-in")
        args.goal = _scene(args, bundle.channels).default_goal
        print(f"goal: {args.goal}")
    for note in goal_notes(bundle, args.goal):
        print(note, file=sys.stderr)
    image = _first_image(args, bundle.image_shape, bundle.channels)  # [h, w, C] uint8
    p = plan(bundle, image[None], [args.goal], config, jax.random.key(args.seed))
    os.makedirs(args.out, exist_ok=True)
    print(viz.write_plan_gif(os.path.join(args.out, "plan.gif"), p, 0, args.goal))
    print(viz.write_tree_png(os.path.join(args.out, "tree.png"), p, 0))
    with open(os.path.join(args.out, "plan.json"), "w") as f:
        json.dump(_summary(p, args.goal, config), f, indent=1)
    print(os.path.join(args.out, "plan.json"))
    for t, (action, value) in enumerate(zip(p.text[0], p.values[0], strict=True)):
        print(f"{t + 1:3d}  {action:40s}  value {value:8.2f}")


if __name__ == "__main__":
    errors.run_main(main)

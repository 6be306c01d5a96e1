"""Planner settings: `PlanConfig`, and the paper's two named settings (Du et al. 2024, App. A,
Language Table):

  video_plans  Table 1 (video-plan accuracy): H 16, B 2, A 4, D 4, 64 DDIM steps, guidance 5,
               temperature 0.3, value clip 50 steps to go over 16-frame clips at a frame stride of
               4 (PAPER_VALUE_CLIP, 0.78125 clips), the worst beam replaced every 5 steps
               (Sec. 2.2). These are PlanConfig's field defaults.
  execution    Table 2 (closed-loop execution): the same with H 2; "branching factor 16" is read
               as A * D = 4 * 4 = 16 candidates per beam, the product Table 1 also uses. The loop
               around it (16-frame clips, the goal policy 4 times on each of the first 16 frames,
               1500 steps, early stop on success) is `eval.closed_loop.execution_loop`.

`setting(name, **overrides)` gives one by name; a smaller budget (a CPU-sized run) is the same
setting with overrides, and `describe` names it with the fields that differ from the paper's."""

from __future__ import annotations

import dataclasses
import math

# The paper's value clip (Language Table): 50 steps to go over clips of 16 frames 4 control steps
# apart, i.e. 50 / 64 of the progress one clip makes on pace. In clips, so that it scales with
# the clip's span: 50 steps would discard a paper clip's 64 steps of progress, and admit 2.5x the
# 20 a `cpu` clip (4 frames, stride 5) can make.
PAPER_VALUE_CLIP = 50 / (16 * 4)  # clips
# A clip admits at most one clip of progress on pace; a value clip of more clips than this
# discards nothing and is far likelier steps written where clips were meant.
MAX_VALUE_CLIP = 10.0  # clips

# Classifier-free guidance past this only saturates frames (the paper uses 5); a larger value
# is far likelier a typo than an experiment.
MAX_GUIDANCE = 100.0


# PlanConfig's integer fields (validated as ints; flags of every planner command line).
_INT_FIELDS = ("beams", "text_branch", "video_branch", "horizon", "replace_every", "ddim_steps")


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    """Budget and sampling settings of Algorithm 1.

    beams B, text_branch A (actions proposed per beam), video_branch D (clips per action), horizon H
    (planning steps; the plan has 1 + H * S frames). Every `replace_every` steps (the paper: 5) the
    worst beam is replaced by a copy of the best. A candidate whose value exceeds its beam's
    current value by more than `value_clip` clips of progress is discarded, which stops the
    planner from exploiting the value function: in the value's steps to go the threshold is
    value_clip x the bundle's clip span (`Bundle.clip_span`: S frames x frame_stride control
    steps; `value_clip_in_steps`). None takes the bundle's own clip (`Bundle.value_clip`,
    recorded at export), or the paper's PAPER_VALUE_CLIP for a bundle that records none.
    `use_value=False` is the paper's "VLP (No Value Function)": each beam takes the policy's
    first action and a random one of its clips.
    `max_candidates_per_call` bounds how many clips one video-model call generates (None: all
    N * B * A * D at once). The field defaults are the paper's video_plans setting (the module
    docstring)."""

    beams: int = 2
    text_branch: int = 4
    video_branch: int = 4
    horizon: int = 16
    replace_every: int = 5
    value_clip: float | None = None  # clips of progress; None: the bundle's, else the paper's
    ddim_steps: int = 64
    guidance: float = 5.0
    temperature: float = 0.3
    use_value: bool = True
    max_candidates_per_call: int | None = None
    keep_tree_clips: bool = True

    @property
    def candidates_per_beam(self) -> int:
        return self.text_branch * self.video_branch

    def validate(self) -> PlanConfig:
        """Raises ValueError naming the first bad field; returns self."""
        for name in _INT_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"PlanConfig.{name} must be an int, got {value!r}")
        budget = self.beams * self.text_branch * self.video_branch
        if min(self.beams, self.text_branch, self.video_branch) < 1:
            raise ValueError(
                "PlanConfig needs beams, text_branch and video_branch >= 1, got "
                f"B={self.beams}, A={self.text_branch}, D={self.video_branch} (B*A*D={budget})"
            )
        if self.horizon < 1:
            raise ValueError(f"PlanConfig.horizon must be >= 1, got {self.horizon}")
        if self.replace_every < 1:
            raise ValueError(
                f"PlanConfig.replace_every must be >= 1 (use a value > horizon to never replace), "
                f"got {self.replace_every}"
            )
        if self.ddim_steps < 1:
            raise ValueError(f"PlanConfig.ddim_steps must be >= 1, got {self.ddim_steps}")
        if self.value_clip is not None:
            check_value_clip(self.value_clip, "PlanConfig.value_clip")
        if not 0 <= self.temperature < math.inf:
            raise ValueError(
                f"PlanConfig.temperature must be finite and >= 0, got {self.temperature}"
            )
        if not 0 <= self.guidance <= MAX_GUIDANCE:
            raise ValueError(
                f"PlanConfig.guidance must be in [0, {MAX_GUIDANCE}] (the paper uses 5), "
                f"got {self.guidance}"
            )
        for name in ("use_value", "keep_tree_clips"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PlanConfig.{name} must be a bool, got {getattr(self, name)!r}")
        m = self.max_candidates_per_call
        if m is not None and (not isinstance(m, int) or isinstance(m, bool) or m < 1):
            raise ValueError(
                f"PlanConfig.max_candidates_per_call must be None or an int >= 1, got {m!r}"
            )
        return self


def check_value_clip(value, name: str) -> float:
    """`value` as a float when it is a value clip (clips of progress, in (0, MAX_VALUE_CLIP]);
    else one ValueError line naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number of clips, got {value!r}")
    if not 0 < value <= MAX_VALUE_CLIP:
        raise ValueError(
            f"{name} must be in (0, {MAX_VALUE_CLIP:g}] clips of progress (the paper's 50 steps "
            f"to go over 16-frame clips at stride 4 are {PAPER_VALUE_CLIP} clips), got {value!r}"
        )
    return float(value)


def value_clip_in_clips(config: PlanConfig, bundle=None) -> float:
    """The value clip `config` plans with on `bundle`, in clips: the config's own, else the
    bundle's recorded clip (`bundle.value_clip`), else the paper's."""
    if config.value_clip is not None:
        return float(config.value_clip)
    recorded = getattr(bundle, "value_clip", None)
    return PAPER_VALUE_CLIP if recorded is None else float(recorded)


def value_clip_in_steps(config: PlanConfig, bundle) -> float:
    """The value clip in the value's units (steps to go): clips x the bundle's clip span."""
    return value_clip_in_clips(config, bundle) * bundle.clip_span


def for_bundle(config: PlanConfig, bundle) -> PlanConfig:
    """`config` with its value clip made explicit (in clips) for `bundle` (or None), so a stored
    setting says which clip it planned with."""
    return dataclasses.replace(config, value_clip=value_clip_in_clips(config, bundle))


SETTINGS = {
    "video_plans": PlanConfig(),
    "execution": PlanConfig(horizon=2),
}


def setting(name: str, **overrides) -> PlanConfig:
    """The named setting (a key of SETTINGS) with `overrides` (PlanConfig fields), validated."""
    if name not in SETTINGS:
        raise ValueError(f"unknown planner setting {name!r}; known: {', '.join(SETTINGS)}")
    fields = {f.name for f in dataclasses.fields(PlanConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"PlanConfig has no field(s) {unknown}; fields: {sorted(fields)}")
    return dataclasses.replace(SETTINGS[name], **overrides).validate()


def differences(name: str, config: PlanConfig, bundle=None) -> dict:
    """field -> (value, paper's value) where `config` differs from the named setting's search
    budget and sampling (fields that only shape the output, like keep_tree_clips, are left out).
    The value clip is compared in clips, as planned with on `bundle` (`value_clip_in_clips`)."""
    paper = SETTINGS[name]
    skip = {"keep_tree_clips", "max_candidates_per_call"}
    out = {}
    for f in dataclasses.fields(PlanConfig):
        ours, theirs = getattr(config, f.name), getattr(paper, f.name)
        if f.name == "value_clip":
            ours, theirs = value_clip_in_clips(config, bundle), PAPER_VALUE_CLIP
        if f.name not in skip and ours != theirs:
            out[f.name] = (ours, theirs)
    return out


def describe_value_clip(config: PlanConfig, bundle=None) -> str:
    """The value clip in clips and in steps to go over `bundle`'s clip span, e.g. "value clip
    0.78 clips (15.6 steps)" (only the clips without a bundle)."""
    clips = value_clip_in_clips(config, bundle)
    if bundle is None:
        return f"value clip {clips:.2f} clips"
    return f"value clip {clips:.2f} clips ({clips * bundle.clip_span:.1f} steps)"


def describe(name: str, config: PlanConfig, bundle=None) -> str:
    """E.g. "execution (paper: H 2, B 2, A 4, D 4, 64 DDIM steps, guidance 5.0, ...)" or, at a
    smaller budget, "video_plans, smaller than the paper's: horizon 4 (paper 16), ddim_steps 16
    (paper 64); ..." with the full budget after it. The value clip is printed in clips and, given
    the `bundle` planned with, in its steps to go ("value clip 0.78 clips (15.6 steps)")."""
    c = config
    budget = (
        f"H {c.horizon}, B {c.beams}, A {c.text_branch}, D {c.video_branch}, {c.ddim_steps} DDIM "
        f"steps, guidance {c.guidance}, temperature {c.temperature}, "
        f"{describe_value_clip(c, bundle)}, replace every {c.replace_every}"
        + ("" if c.use_value else ", no value")
    )
    diff = differences(name, config, bundle)
    if not diff:
        return f"{name} (the paper's: {budget})"
    changed = ", ".join(f"{k} {v} (paper {p})" for k, (v, p) in diff.items())
    return f"{name}, changed from the paper's: {changed}; in all: {budget}"


# ---------------------------------------------------------------- command-line flags, defined once

# The PlanConfig fields a command line sets (use_value and the output-shaping fields are flags of
# their own where a command offers them).
PLAN_FLAGS = _INT_FIELDS + ("guidance", "temperature", "value_clip")
_HELP = {
    "beams": "B, beams of the search",
    "text_branch": "A, text actions proposed per beam",
    "video_branch": "D, clips generated per action",
    "horizon": "H, planning steps (the plan has 1 + H * S frames)",
    "replace_every": "replace the worst beam by the best every this many steps",
    "ddim_steps": "DDIM steps per clip",
    "guidance": "classifier-free guidance weight",
    "temperature": "sampling temperature of the VLM policy",
    "value_clip": "discard clips whose value jumps by more than this many clips of progress "
    "(one clip: S frames x frame stride steps to go; default: the bundle's, else 50/64)",
}


def _field_type(name: str):
    kind = str({f.name: f.type for f in dataclasses.fields(PlanConfig)}[name])
    return float if "float" in kind else int


def add_plan_flags(parser, defaults=None, fields=PLAN_FLAGS, title="planner"):
    """Adds --beams, --text-branch, ... (one per PlanConfig field in `fields`, typed from it) to an
    argparse parser, in a group named `title`. `defaults` (a PlanConfig or a mapping) sets their
    defaults; a field without one defaults to None, read by `plan_from_flags` as "the base
    setting's"."""
    if isinstance(defaults, PlanConfig):
        defaults = dataclasses.asdict(defaults)
    defaults = dict(defaults or {})
    group = parser.add_argument_group(title)
    for name in fields:
        value = defaults.get(name)
        shown = "the setting's" if value is None else value
        group.add_argument(
            "--" + name.replace("_", "-"),
            type=_field_type(name),
            default=value,
            help=f"{_HELP[name]} (default: {shown})",
        )
    return group


def plan_from_flags(args, base: PlanConfig, fields=PLAN_FLAGS) -> PlanConfig:
    """`base` with every flag of `fields` that `args` (from `add_plan_flags`) set, validated."""
    overrides = {f: getattr(args, f) for f in fields if getattr(args, f, None) is not None}
    return dataclasses.replace(base, **overrides).validate()


def parse_overrides(items, *configs) -> list[dict]:
    """KEY=VALUE strings -> one overrides dict per dataclass type in `configs` (PlanConfig first,
    say, then a loop config), each value typed by its field; a key no config has is an error
    naming the known ones."""
    tables = [{f.name: str(f.type) for f in dataclasses.fields(c)} for c in configs]
    out = [{} for _ in configs]
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise ValueError(f"an override is KEY=VALUE, got {item!r}")
        where = next((i for i, t in enumerate(tables) if key in t), None)
        if where is None:
            known = sorted(k for t in tables for k in t)
            raise ValueError(f"unknown setting field {key!r}; known: {', '.join(known)}")
        kind = tables[where][key]
        try:
            if "bool" in kind:
                if value.lower() not in ("1", "true", "yes", "0", "false", "no"):
                    raise ValueError
                typed = value.lower() in ("1", "true", "yes")
            elif "float" in kind:
                typed = None if "None" in kind and value.lower() == "none" else float(value)
            elif "int" in kind:
                typed = None if value.lower() == "none" else int(value)
            else:
                typed = value
        except ValueError:
            what = kind.replace(" | None", "")
            raise ValueError(f"{key} takes {what} values, got {value!r}") from None
        out[where][key] = typed
    return out

"""Low-level policies that turn plans into actions of `config.action_dim` dimensions (on the
tabletop, 2-D end-effector motions in metres).

One module family, three kinds (`config.kind`):
  * "goal": goal-conditioned policy pi_c(x_t, x_goal) -> u_t that executes each plan frame
    (LAVA-like: a ResNet-style encoder for the observation, a second one for the goal image,
    tokens fused by transformer layers, MLP head);
  * "inverse": inverse dynamics (x_t, x_{t+1}) -> u_t, the same network with its own params;
  * "language": language-conditioned behaviour cloning (x_t, text) -> u_t, for the LAVA-style
    baseline (long-horizon goal) and the text-only-planner baseline (short-horizon instruction).

Actions are regressed in units of `config.action_scale` metres with a tanh-bounded head, so the
policy can never command more than `action_scale` per axis. Images (observation and goal) are
float32 [B, H, W, C] with C = `layers.channels(config)`: the views it reads, concatenated along
channels.

Two networks (`config.arch`):
  * "keypoints" (the default of every experiment): Language Table's and robomimic's shape. Full-
    resolution convs over [observation, goal, their difference, x/y coordinate channels] (the
    language kind: the observation alone, each conv FiLMed by the pooled text), then a spatial
    softmax: each of `keypoints` channels becomes the expected (x, y) of its activation, so the
    head reads *where* the pusher, the goal's pusher and the blocks are, not only that something
    moved. The proprioception of `state_keys` (the tabletop's effector position and setpoint, the
    kitchen's 14 joints) joins the keypoints before the MLP head. With `action_relative`, the
    action is regressed as its offset from the state's first `action_dim` values (the kitchen's
    joint targets from the joints), so holding still is the zero of the head.
  * "reader" (the tabletop's goal policy): read, then act. A keypoint reader (`Reader`: three
    small full-resolution convs, one spatial-softmax heatmap per object) finds the scene's
    objects -- the 8 blocks and the pusher -- in the observation and in the goal image, in the
    board's own frame (metres); an MLP reads both sets of positions, their difference, the
    proprioception and, where `goal_steps` is set, the control steps left to reach the goal
    frame. `train.policy` trains the reader first on the dataset's own frames against the true
    positions (`reader_targets`), then the MLP on the frozen reader's readings: with perfect
    positions the same MLP follows the expert's frames to 90 / 80 / 80% of the expert's
    completions (README, "Executors"), so the network spends its capacity where the plan's
    information is.
  * "conv_pool" (bundles trained before keypoints; a config without `arch`): three 3x3 convs and
    a global average pool: a 7x7 receptive field and no position information.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vlp_jax.models import layers
from vlp_jax.text import BOS

KINDS = ("goal", "inverse", "language")


# The config keys a policy reads; each experiment's sizes are in `configs/` (models.<name>.model).
# For "language", `vocab_size` is set from the tokenizer before `init`.
CONFIG_KEYS = (
    "kind", "name", "image_size", "action_dim", "action_scale", "mlp_ratio", "dropout",
    "vocab_size", "text_len", "width", "heads", "depth", "text_depth", "stage_channels",
    "blocks_per_stage",
)
# Keys a config may omit, and what omitting them means (the network of the first bundles).
OPTIONAL_KEYS = layers.OPTIONAL_KEYS | {
    "arch": "conv_pool",
    "keypoints": 32,  # spatial-softmax keypoints ("keypoints")
    "state_keys": (),  # proprioception the policy reads, by dataset / observation key
    "state_dim": 0,  # their total size
    "action_relative": False,  # regress the action as an offset from the state
    # Auxiliary targets ("keypoints"): state arrays, by dataset key, that a second head reads off
    # the keypoints during training only -- of the observation and, for the goal and inverse
    # kinds, of the goal frame too (where the pusher and the blocks are now and in the plan).
    # Standardised by `aux_mean` / `aux_std` (per value; `train.policy` measures them on the
    # training split before it builds the network), weighted by `aux_weight` beside the action
    # loss. Without `aux_mean` the network has no auxiliary head and the loss is the action's.
    "aux_keys": (),
    "aux_weight": 1.0,
    "aux_mean": (),
    "aux_std": (),
    # Action chunks (ACT): the head predicts the `chunk` consecutive actions u_t .. u_{t+chunk-1}
    # ("keypoints" only). The inverse kind's chunk is its spacing: the actions that lead from
    # x_t to x_{t+spacing}, executed one after another instead of their mean repeated.
    "chunk": 1,
    # The "reader" arch: `reader_points` keypoints (one per object of `reader_targets`, the
    # dataset state arrays whose first two values per object are its (x, y): the tabletop's 8
    # blocks and its pusher), from convs `reader_width` wide, on a pixel grid spanning
    # `reader_extent` = (x of the top edge, x of the bottom edge, y of the left edge, y of the
    # right edge) in metres (the scene's orthographic camera). The reader trains first
    # (`reader_steps` at batch `reader_batch`, Adam at `reader_lr`, cosine-decayed).
    "reader_points": 9,
    "reader_width": 16,
    "reader_extent": (),
    "reader_targets": ("block_poses", "effector_translation"),
    "reader_steps": 4000,
    "reader_batch": 64,
    "reader_lr": 1e-3,
    # An auxiliary target for the reader: each object's heading, read off the same features as
    # its offset, weighted `reader_yaw` beside the position loss (0: none). `reader_yaw_orders`
    # gives each point's rotational symmetry n (the target is (cos n*yaw, sin n*yaw) of the
    # third value of its `reader_targets` array; 0: no heading, e.g. the pusher). A moon's drawn
    # centre lies behind its true one along its yaw: knowing the yaw, the offset can undo it.
    "reader_yaw": 0.0,
    "reader_yaw_orders": (),
    # The goal kind: the policy also reads how many control steps are left before it should
    # be at the goal frame (the state key "goal_steps"; the closed loop and the sampler give it),
    # divided by `goal_steps_scale` (the plan's frame spacing).
    "goal_steps": False,
    "goal_steps_scale": 5,
    # The "reader" head also reads every reading relative to the effector (the first state
    # pair): where each block and the goal's pusher lie from the pusher, now and in the goal
    # frame, and the effector's setpoint from it (its velocity). An MLP can form differences
    # itself, but only approximately; an expert pushes by exactly these offsets.
    "reader_relative": False,
    # A reader of values rather than positions (the kitchen: ("joints",), its 14 joint positions
    # read off the four views): the state arrays the reader regresses, flattened per example,
    # standardised by `reader_mean` / `reader_std` (per value; `train.policy` measures them on
    # the training split). Set, the reader is a `ValueReader` and the head reads standardised
    # values and the raw state; `reader_extent`, `reader_targets` and `reader_yaw` are unused.
    "reader_values": (),
    "reader_mean": (),
    "reader_std": (),
    # A value reader of the pair (the goal kind): it reads the observation and the goal frame
    # together, each view's two frames and their difference, and returns how far the values
    # move from the one to the other (the goal frame's less the observation's; `reader_mean` /
    # `reader_std` are then those of the change). A few plan steps move a kitchen joint by a
    # few hundredths of a radian, below what reading each frame alone resolves.
    "reader_pair": False,
}
ARCHS = ("keypoints", "conv_pool", "reader")
GOAL_STEPS = "goal_steps"  # the state key of the steps left to the goal frame


def option(config, key: str):
    """config[key], or what omitting it means (OPTIONAL_KEYS)."""
    value = config.get(key, OPTIONAL_KEYS[key])
    tuples = ("state_keys", "aux_keys", "aux_mean", "aux_std", "reader_extent", "reader_targets",
              "reader_yaw_orders", "reader_values", "reader_mean", "reader_std")
    return tuple(value) if key in tuples else value


def required_keys(config: ml_collections.ConfigDict) -> set[str]:
    """The dotted keys a policy config must hold; raises ValueError for an unknown kind."""
    if config.get("kind") not in KINDS:
        raise ValueError(f"unknown policy kind {config.get('kind')!r}; expected one of {KINDS}")
    return set(CONFIG_KEYS)


class Policy(nn.Module):
    """(image, goal image or text tokens) -> normalised action in [-1, 1]^action_dim."""

    config: ml_collections.ConfigDict

    @nn.compact
    def __call__(self, images, condition, state=None, train: bool = False, aux: bool = False,
                 points=None):
        c = self.config
        if option(c, "arch") == "keypoints":
            return self._keypoints(images, condition, state, train, aux)
        if option(c, "arch") == "reader":
            return self._read_then_act(images, condition, state, train, points)
        if c.kind == "language":
            obs, _ = layers.ImageEncoder(
                c.width,
                tuple(c.stage_channels),
                c.blocks_per_stage,
                channels=layers.channels(c),
                name="obs_encoder",
            )(images)  # [B, N, D]
            text, text_mask = layers.TextEncoder(
                c.vocab_size,
                c.width,
                c.text_depth,
                c.heads,
                c.text_len,
                c.mlp_ratio,
                c.dropout,
                name="text_encoder",
            )(condition, train)  # [B, L, D], [B, L]
            types = self.param("type_embedding", nn.initializers.normal(0.02), (2, c.width))
            x = jnp.concatenate([obs + types[0], text + types[1]], axis=1)  # [B, N + L, D]
            mask = jnp.concatenate([jnp.ones(obs.shape[:2], bool), text_mask], axis=1)
        else:
            # The pusher moves about a pixel per control step at 24x40. Full-resolution convs
            # over the stacked pair and its difference, averaged over the image, see that motion
            # wherever it happens; token encoders that downsample first (one per image, or one
            # over the pair) learned only the zero action in the same budget.
            x = jnp.concatenate(
                [images, condition, 0.5 + 0.5 * (condition - images)], axis=-1
            ) * 2.0 - 1.0  # [B, H, W, 3C]
            for channels in (*c.stage_channels, c.stage_channels[-1]):
                x = nn.relu(nn.Conv(channels, (3, 3))(x))  # [B, H, W, C]
            pooled = x.mean(axis=(1, 2))  # [B, C]
            h = nn.gelu(nn.Dense(c.width * c.mlp_ratio)(pooled))
            return jnp.tanh(nn.Dense(c.action_dim)(h))  # [B, action_dim]
        for _ in range(c.depth):
            x = layers.TransformerBlock(c.width, c.heads, c.mlp_ratio, c.dropout)(
                x, key_mask=mask, train=train
            )
        w = mask[..., None].astype(x.dtype)
        pooled = nn.LayerNorm()((x * w).sum(axis=1) / w.sum(axis=1))  # [B, D]
        h = nn.gelu(nn.Dense(c.width * c.mlp_ratio)(pooled))
        return jnp.tanh(nn.Dense(c.action_dim)(h))  # [B, action_dim]

    def _keypoints(self, images, condition, state, train, aux=False):
        c = self.config
        b, h, w, _ = images.shape
        if c.kind == "language":
            text, text_mask = layers.TextEncoder(
                c.vocab_size, c.width, c.text_depth, c.heads, c.text_len, c.mlp_ratio,
                c.dropout, name="text_encoder",
            )(condition, train)  # [B, L, D], [B, L]
            m = text_mask[..., None].astype(text.dtype)
            text = (text * m).sum(axis=1) / jnp.maximum(m.sum(axis=1), 1.0)  # [B, D]
            x = images
        else:
            text = None
            x = jnp.concatenate([images, condition, 0.5 + 0.5 * (condition - images)], axis=-1)
        rows = jnp.linspace(-1.0, 1.0, h)[:, None] * jnp.ones((1, w))  # [H, W]
        cols = jnp.ones((h, 1)) * jnp.linspace(-1.0, 1.0, w)[None, :]  # [H, W]
        coords = jnp.broadcast_to(jnp.stack([rows, cols], -1), (b, h, w, 2))
        x = jnp.concatenate([x * 2.0 - 1.0, coords], axis=-1)  # [B, H, W, C' + 2]
        for i, channels in enumerate((*c.stage_channels, c.stage_channels[-1])):
            x = nn.Conv(channels, (5, 5) if i == 0 else (3, 3))(x)  # [B, H, W, C]
            if text is not None:
                x = layers.film(x, nn.Dense(2 * channels)(text)[:, None, None, :])
            x = nn.relu(x)
        k = option(c, "keypoints")
        logits = nn.Conv(k, (1, 1))(x).reshape(b, h * w, k)  # [B, HW, K]
        temperature = self.param("softmax_temperature", nn.initializers.ones, (k,))
        attention = jax.nn.softmax(logits / temperature, axis=1)  # [B, HW, K]
        points = jnp.einsum("bpk,pc->bkc", attention, coords[0].reshape(h * w, 2))  # [B, K, 2]
        features = [points.reshape(b, 2 * k), x.max(axis=(1, 2))]  # where, and how strongly
        if text is not None:
            features.append(text)
        if option(c, "state_keys"):
            features.append(nn.Dense(c.width)(state))
        hidden = jnp.concatenate(features, axis=-1)
        for _ in range(2):
            hidden = nn.gelu(nn.Dense(c.width * c.mlp_ratio)(hidden))
        k_act = option(c, "chunk")
        action = jnp.tanh(nn.Dense(c.action_dim * k_act)(hidden))  # [B, chunk * action_dim]
        if k_act > 1:
            action = action.reshape(b, k_act, c.action_dim)  # [B, chunk, action_dim]
        if not aux_dim(c):
            return (action, None) if aux else action
        # Built in every mode so init creates its params; only the loss reads it.
        where = jnp.concatenate(features[:2], axis=-1)
        a = nn.gelu(nn.Dense(c.width * c.mlp_ratio, name="aux_hidden")(where))
        aux_pred = nn.Dense(aux_dim(c), name="aux_out")(a)  # [B, aux_dim]
        return (action, aux_pred) if aux else action

    def _read_then_act(self, images, condition, state, train, points=None):
        """`points`: the reader's readings of (image, goal) [B, 2, K, 2] when the caller has them
        (training the head on a frozen reader); else the reader reads both images."""
        c = self.config
        reader = reader_module(c, name="reader")
        values = reads_values(c)
        if points is None:
            if c.kind == "language":
                points = reader(images)[:, None]
            elif option(c, "reader_pair"):
                points = reader(jnp.concatenate([images, condition], axis=-1))[:, None]
            else:
                points = jnp.stack([reader(images), reader(condition)], axis=1)
        if values:  # [B, F, V], standardised by the reader itself
            centre, half = 0.0, 1.0
        else:
            centre, half = board_frame(c)
        points = jax.lax.stop_gradient((points - centre) / half)  # [B, F, K, 2], board units
        b = points.shape[0]
        features = [points.reshape(b, -1)]
        if c.kind != "language":
            if points.shape[1] > 1:  # a pair reader's one reading is already the change
                features.append((points[:, 1] - points[:, 0]).reshape(b, -1))
        else:
            text, text_mask = layers.TextEncoder(
                c.vocab_size, c.width, c.text_depth, c.heads, c.text_len, c.mlp_ratio,
                c.dropout, name="text_encoder",
            )(condition, train)  # [B, L, D], [B, L]
            m = text_mask[..., None].astype(text.dtype)
            features.append((text * m).sum(axis=1) / jnp.maximum(m.sum(axis=1), 1.0))
        if state_dim(c) and values:  # joints and targets in radians: read as they are
            features.append(state[:, : state_dim(c) - goal_steps_dim(c)])
            if goal_steps_dim(c):
                features.append(state[:, -1:] / option(c, "goal_steps_scale"))
        elif state_dim(c):
            body = state[:, : state_dim(c) - goal_steps_dim(c)]
            pairs = body.reshape(b, -1, 2)
            features.append(((pairs - centre) / half).reshape(b, -1))  # positions, board units
            if option(c, "reader_relative"):
                effector = (pairs[:, :1] - centre) / half  # [B, 1, 2]
                features.append((points - effector[:, None]).reshape(b, -1))
                features.append((((pairs[:, 1:] - centre) / half) - effector).reshape(b, -1))
            if goal_steps_dim(c):
                features.append(state[:, -1:] / option(c, "goal_steps_scale"))
        hidden = jnp.concatenate(features, axis=-1)
        for _ in range(3):
            hidden = nn.gelu(nn.Dense(c.width * c.mlp_ratio)(hidden))
        k_act = option(c, "chunk")
        action = jnp.tanh(nn.Dense(c.action_dim * k_act)(hidden))
        return action.reshape(b, k_act, c.action_dim) if k_act > 1 else action


class Reader(nn.Module):
    """Keypoint reader: f32 images [M, H, W, C] in [0, 1] -> positions [M, points, 2] (metres,
    in the frame of `extent`). Each keypoint is the expectation of its heatmap's softmax over
    the pixel centres' board coordinates (translation-equivariant, a fraction of a pixel), plus
    an offset that each keypoint reads off what lies under its own heatmap (the features it
    pools, its spread and a 7x7-pixel glimpse of the image around it): what a block looks like
    says where its centre is. A moon's drawn crescent lies 0.8-0.95 cm behind its centre along
    its yaw; heatmaps alone, and offsets from the pooled features alone, read the crescent
    (README, "Executors")."""

    points: int
    width: int
    extent: tuple
    headings: bool = False  # also read each object's heading (`reader_yaw`)

    @nn.compact
    def __call__(self, images, with_headings: bool = False):
        """Positions [M, points, 2]; with `with_headings` also the headings [M, points, 2]
        ((cos, sin) of each point's symmetry order times its yaw; a reader built with
        `headings`)."""
        m, h, w, _ = images.shape
        x = images * 2.0 - 1.0
        # 16 channels: 32 made each step 4x slower on a 2-core CPU (XLA's small convs) for
        # little accuracy; a 13x13 receptive field spans a block and its neighbours.
        for size, dilation in ((5, 1), (3, 2), (3, 2)):
            x = nn.relu(nn.Conv(self.width, (size, size), kernel_dilation=dilation)(x))
        heat = nn.Conv(self.points, (1, 1), name="heatmaps")(x).reshape(m, h * w, self.points)
        grid = jnp.asarray(reader_grid(h, w, self.extent)).reshape(h * w, 2)  # [P, 2]
        attention = jax.nn.softmax(heat, axis=1)  # [M, P, K]
        centroid = jnp.einsum("mpk,pc->mkc", attention, grid)  # [M, K, 2]
        pixel = jnp.abs(grid[w + 1] - grid[0])  # [2] one pixel's size (x, y), metres
        # What lies under each heatmap: the features it pools, its spread (second moments, in
        # pixels) and a glimpse of the image itself around the heatmap's centroid, which
        # together say how the object there is turned.
        local = jnp.einsum("mpk,mpc->mkc", attention, x.reshape(m, h * w, self.width))
        d = (grid[None, :, None, :] - centroid[:, None]) / pixel  # [M, P, K, 2]
        moments = jnp.stack([jnp.einsum("mpk,mpk->mk", attention, d[..., i] * d[..., j])
                             for i, j in ((0, 0), (0, 1), (1, 1))], -1)  # [M, K, 3]
        x_top, x_bottom, y_left, y_right = (float(v) for v in self.extent)
        centre = jax.lax.stop_gradient(centroid)
        rows = (centre[..., 0] - x_top) / (x_bottom - x_top) * h - 0.5  # [M, K] pixel index
        cols = (centre[..., 1] - y_left) / (y_right - y_left) * w - 0.5
        patch = glimpse(images, rows, cols, GLIMPSE)  # [M, K, G, G, C]
        features = jnp.concatenate([local, moments, patch.reshape(m, self.points, -1)], -1)
        # A small MLP per keypoint; its output layer starts at zero, so training starts at the
        # plain soft-argmax.
        f, hidden = features.shape[-1], 64
        w1 = self.param("offset_hidden", nn.initializers.lecun_normal(batch_axis=(0,)),
                        (self.points, f, hidden))
        b1 = self.param("offset_hidden_bias", nn.initializers.zeros, (self.points, hidden))
        w2 = self.param("offset_kernel", nn.initializers.zeros, (self.points, hidden, 2))
        b2 = self.param("offset_bias", nn.initializers.zeros, (self.points, 2))
        a = nn.gelu(jnp.einsum("mkf,kfh->mkh", features, w1) + b1)
        offset = jnp.einsum("mkh,khd->mkd", a, w2) + b2  # [M, K, 2] pixels
        positions = centroid + offset * pixel
        if not self.headings:
            if with_headings:
                raise ValueError("this reader was built without headings (reader_yaw = 0)")
            return positions
        w3 = self.param("heading_kernel", nn.initializers.zeros, (self.points, hidden, 2))
        b3 = self.param("heading_bias", nn.initializers.zeros, (self.points, 2))
        heading = jnp.einsum("mkh,khd->mkd", a, w3) + b3
        return (positions, heading) if with_headings else positions


class ValueReader(nn.Module):
    """Value reader: f32 images [M, H, W, 3 * views] in [0, 1] -> standardised values [M,
    outputs] (the kitchen's 14 joint positions). Each view (3 channels) goes through the same
    full-resolution convs over its pixels and x/y coordinate channels, then a spatial softmax
    of `points` keypoints per view (Language Table's and robomimic's shape: where the arm's
    parts are in each view) and the channels' maxima; an MLP reads every view's keypoints and
    maxima, with a learned embedding of which view it is."""

    points: int
    width: int
    outputs: int
    pair: bool = False  # images [M, H, W, 2 * 3 * views]: the observation's views, the goal's

    @nn.compact
    def __call__(self, images):
        m, h, w, c = images.shape
        frames = 2 if self.pair else 1
        views = c // (3 * frames)
        x = images.reshape(m, h, w, frames, views, 3).transpose(0, 4, 1, 2, 3, 5)
        x = x.reshape(m * views, h, w, frames, 3)  # [M * V, H, W, F, 3]
        if self.pair:  # each view's two frames and their difference
            x = jnp.concatenate([x, 0.5 + 0.5 * (x[..., 1:, :] - x[..., :1, :])], axis=3)
        x = x.reshape(m * views, h, w, -1)
        x = jnp.concatenate([x * 2.0 - 1.0, jnp.broadcast_to(_coords(h, w), (m * views, h, w, 2))],
                            -1)
        # The first conv halves the resolution: four views cost a 2-core CPU four times one, and
        # the soft-argmax still places a keypoint to a fraction of a (half-resolution) pixel.
        x = nn.relu(nn.Conv(self.width, (5, 5), strides=2)(x))  # [M * V, H / 2, W / 2, width]
        for _ in range(2):
            x = nn.relu(nn.Conv(self.width, (3, 3))(x))
        _, h2, w2, _ = x.shape
        heat = nn.Conv(self.points, (1, 1), name="heatmaps")(x).reshape(m * views, h2 * w2,
                                                                        self.points)
        attention = jax.nn.softmax(heat, axis=1)  # [M * V, P, K]
        where = jnp.einsum("npk,pc->nkc", attention, _coords(h2, w2).reshape(h2 * w2, 2))
        strength = x.max(axis=(1, 2))  # [M * V, width]
        per_view = jnp.concatenate([where.reshape(m * views, -1), strength], -1).reshape(
            m, views, -1)
        embed = self.param("view_embedding", nn.initializers.normal(0.02),
                           (views, per_view.shape[-1]))
        hidden = (per_view + embed).reshape(m, -1)
        for _ in range(2):
            hidden = nn.gelu(nn.Dense(256)(hidden))
        return nn.Dense(self.outputs)(hidden)  # [M, outputs]


def _coords(h: int, w: int) -> jax.Array:
    """(row, col) of every pixel [h, w, 2], each from -1 to 1 across the image."""
    rows = jnp.linspace(-1.0, 1.0, h)[:, None] * jnp.ones((1, w))
    cols = jnp.ones((h, 1)) * jnp.linspace(-1.0, 1.0, w)[None, :]
    return jnp.stack([rows, cols], -1)


GLIMPSE = 7  # pixels on a side of the patch each keypoint looks at around its centroid


def glimpse(images, rows, cols, size: int):
    """Bilinear patches [M, K, size, size, C] of images [M, H, W, C] centred on (rows, cols)
    [M, K] (pixel indices, fractional; edge pixels repeat outside the image)."""
    offsets = jnp.arange(size, dtype=jnp.float32) - (size - 1) / 2
    r = rows[..., None, None] + offsets[:, None]  # [M, K, S, 1]
    c = cols[..., None, None] + offsets[None, :]  # [M, K, 1, S]
    r, c = jnp.broadcast_arrays(r, c)  # [M, K, S, S]

    def one(image, r, c):  # [H, W, C], [K, S, S] -> [K, S, S, C]
        return jnp.stack([
            jax.scipy.ndimage.map_coordinates(image[..., i], [r, c], order=1, mode="nearest")
            for i in range(image.shape[-1])
        ], axis=-1)

    return jax.vmap(one)(images, r, c)


def reader_grid(height: int, width: int, extent) -> np.ndarray:
    """(x, y) metres of every pixel centre [height, width, 2] for an image spanning `extent` =
    (x at the top edge, x at the bottom edge, y at the left edge, y at the right edge)."""
    if len(extent) != 4:
        raise ValueError(
            f"reader_extent must be (x_top, x_bottom, y_left, y_right) in metres, got {extent!r}"
        )
    x_top, x_bottom, y_left, y_right = (float(v) for v in extent)
    x = x_top + (np.arange(height) + 0.5) * (x_bottom - x_top) / height
    y = y_left + (np.arange(width) + 0.5) * (y_right - y_left) / width
    return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1).astype(np.float32)


def board_frame(config) -> tuple[np.ndarray, np.ndarray]:
    """(centre [2], half extent [2]) of the reader's image in metres: positions are divided into
    board units (-1..1 over the image) before the head reads them."""
    x_top, x_bottom, y_left, y_right = (float(v) for v in option(config, "reader_extent"))
    centre = np.array([(x_top + x_bottom) / 2, (y_left + y_right) / 2], np.float32)
    half = np.array([abs(x_top - x_bottom) / 2, abs(y_left - y_right) / 2], np.float32)
    return centre, half


def reads_values(config) -> bool:
    """Whether a "reader" policy's reader regresses values (`reader_values`), not positions."""
    return bool(option(config, "reader_values"))


def reader_module(config, name: str | None = None) -> Reader | ValueReader:
    """The "reader" arch's reader, as `config` sizes it: keypoint positions, or values."""
    if reads_values(config):
        return ValueReader(option(config, "reader_points"), option(config, "reader_width"),
                           len(option(config, "reader_mean")), bool(option(config, "reader_pair")),
                           name=name)
    return Reader(option(config, "reader_points"), option(config, "reader_width"),
                  option(config, "reader_extent"), bool(option(config, "reader_yaw")), name=name)


def read(params, config, images) -> jax.Array:
    """The reader's positions [M, points, 2] (metres) of images f32 [M, H, W, C] ("reader")."""
    return reader_module(config).apply({"params": params["reader"]}, images)


def reader_value_targets(config, states: dict) -> np.ndarray:
    """A value reader's targets f32 [B, values] (raw: radians for the kitchen's joints): the
    `reader_values` state arrays flattened per example and concatenated."""
    parts = [np.asarray(states[k], np.float32) for k in option(config, "reader_values")]
    return np.concatenate([p.reshape(p.shape[0], -1) for p in parts], axis=-1)


def reader_targets(config, states: dict) -> np.ndarray:
    """The reader's targets f32 [B, points, 2]: the first two values of every object of the
    `reader_targets` state arrays (e.g. block_poses [B, 8, 3] -> 8 points, the pusher [B, 2] ->
    1), in order."""
    out = np.concatenate([value[..., :2] for value in _reader_objects(config, states)], axis=1)
    if out.shape[1] != option(config, "reader_points"):
        raise ValueError(
            f"reader_targets {list(option(config, 'reader_targets'))} hold {out.shape[1]} "
            f"objects but the reader has reader_points={option(config, 'reader_points')}"
        )
    return out


def _reader_objects(config, states: dict) -> list[np.ndarray]:
    """Each `reader_targets` state array as f32 [B, objects, values per object]."""
    out = []
    for key in option(config, "reader_targets"):
        value = np.asarray(states[key], np.float32)
        out.append(value.reshape(value.shape[0], -1, value.shape[-1]))
    return out


def reader_headings(config, states: dict) -> tuple[np.ndarray, np.ndarray]:
    """The reader's heading targets f32 [B, points, 2] ((cos n*yaw, sin n*yaw), n the point's
    `reader_yaw_orders`; yaw the third value of its `reader_targets` array, 0 where it has none)
    and the mask f32 [points] of the points that have one (n > 0)."""
    orders = np.asarray(option(config, "reader_yaw_orders"), np.float32)
    yaw = np.concatenate([
        value[..., 2] if value.shape[-1] > 2 else np.zeros(value.shape[:2], np.float32)
        for value in _reader_objects(config, states)
    ], axis=1) * orders  # [B, K]
    return np.stack([np.cos(yaw), np.sin(yaw)], -1).astype(np.float32), (orders > 0).astype(
        np.float32)


def goal_steps_dim(config) -> int:
    """1 where the policy reads the steps left to its goal frame (the last state value)."""
    return int(bool(option(config, "goal_steps")))


def aux_dim(config) -> int:
    """Size of the auxiliary head's output: len(aux_mean) (0 without aux_keys or before the
    trainer measured aux_mean)."""
    return len(option(config, "aux_mean")) if option(config, "aux_keys") else 0


def aux_frames(config) -> tuple[str, ...]:
    """Which frames the auxiliary head describes, in output order: the observation's state
    ("state") and, for the goal and inverse kinds, the goal frame's ("goal_state")."""
    return ("state",) if config.kind == "language" else ("state", "goal_state")


def aux_targets(config, states: dict) -> np.ndarray:
    """The auxiliary head's target f32 [B, aux_dim'] (numpy, unstandardised; a batch's
    "aux_target"): for each frame of `aux_frames` (a dict of state arrays in `states`), the
    `aux_keys` arrays flattened per example."""
    parts = []
    for frame in aux_frames(config):
        for key in option(config, "aux_keys"):
            value = np.asarray(states[frame][key], np.float32)
            parts.append(value.reshape(value.shape[0], -1))
    return np.concatenate(parts, axis=-1)


def _condition_key(config) -> str:
    return "text" if config.kind == "language" else "goal_image"


def state_dim(config) -> int:
    """Size of the proprioception vector the policy reads (0: images only)."""
    return int(option(config, "state_dim")) if option(config, "state_keys") else 0


def stack_state(config, arrays) -> jax.Array | None:
    """The policy's state input f32 [B, state_dim]: the arrays of `state_keys` (from a batch, an
    observation dict or a dataset) flattened per example and concatenated, or None without."""
    keys = option(config, "state_keys")
    if not keys:
        return None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ValueError(
            f"the {config.kind!r} policy reads state {list(keys)}; missing {missing} (got keys "
            f"{sorted(arrays)})"
        )
    parts = [jnp.asarray(arrays[k], jnp.float32) for k in keys]
    parts = [p.reshape(p.shape[0], -1) for p in parts]
    out = jnp.concatenate(parts, axis=-1)  # [B, state_dim]
    if out.shape[-1] != state_dim(config):
        raise ValueError(
            f"state {list(keys)} has {out.shape[-1]} values per example; the policy was built "
            f"for state_dim={state_dim(config)}"
        )
    return out


def _check_inputs(config, images, condition, state=None) -> int:
    if config.kind not in KINDS:
        raise ValueError(f"config.kind must be one of {KINDS}, got {config.kind!r}")
    if option(config, "arch") not in ARCHS:
        raise ValueError(f"config.arch must be one of {ARCHS}, got {option(config, 'arch')!r}")
    if option(config, "action_relative") and state_dim(config) < config.action_dim:
        raise ValueError(
            f"action_relative needs a state of at least action_dim={config.action_dim} values "
            f"(state_keys {list(option(config, 'state_keys'))}, state_dim {state_dim(config)})"
        )
    chunk = option(config, "chunk")
    if not isinstance(chunk, (int, np.integer)) or isinstance(chunk, bool) or chunk < 1:
        raise ValueError(f"config.chunk must be an int >= 1, got {chunk!r}")
    if chunk > 1 and option(config, "arch") not in ("keypoints", "reader"):
        raise ValueError("chunk > 1 needs arch='keypoints' or 'reader'")
    if option(config, "arch") == "reader":
        check_reader(config)
    if aux_dim(config):
        if option(config, "arch") != "keypoints":
            raise ValueError("aux_keys needs arch='keypoints'")
        if len(option(config, "aux_mean")) != len(option(config, "aux_std")):
            raise ValueError(
                f"aux_mean and aux_std must have one length; got {len(option(config, 'aux_mean'))}"
                f" and {len(option(config, 'aux_std'))}"
            )
    c = layers.channels(config)
    layers.check_images(images, config.image_size, "image", c)
    if config.kind == "language":
        layers.check_tokens(condition, config.text_len, "text")
    else:
        layers.check_images(condition, config.image_size, "goal_image", c)
    if state_dim(config):
        if state is None or jnp.ndim(state) != 2 or jnp.shape(state)[1] != state_dim(config):
            raise ValueError(
                f"state: expected [B, {state_dim(config)}] ({list(option(config, 'state_keys'))}), "
                f"got {None if state is None else jnp.shape(state)}"
            )
        return layers.check_batch(image=images, condition=condition, state=state)
    return layers.check_batch(image=images, condition=condition)


def check_reader(config) -> None:
    """ValueError naming the first "reader" setting no network can be built from."""
    for key in ("reader_points", "reader_width", "reader_steps", "reader_batch"):
        value = option(config, key)
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
            raise ValueError(f"config.{key} must be an int >= 1, got {value!r}")
    if reads_values(config):
        _check_value_reader(config)
    else:
        _check_position_reader(config)
    keys = option(config, "state_keys")
    if goal_steps_dim(config):
        if config.kind != "goal":
            raise ValueError(f"goal_steps is for the goal kind, not {config.kind!r}")
        if not keys or keys[-1] != GOAL_STEPS:
            raise ValueError(
                f"goal_steps needs {GOAL_STEPS!r} as the last of state_keys, got {list(keys)}"
            )


def _check_position_reader(config) -> None:
    extent = option(config, "reader_extent")
    if len(extent) != 4 or extent[0] == extent[1] or extent[2] == extent[3]:
        raise ValueError(
            f"reader_extent must be (x_top, x_bottom, y_left, y_right) in metres with two "
            f"distinct values per axis, got {extent!r}"
        )
    weight, orders = option(config, "reader_yaw"), option(config, "reader_yaw_orders")
    if not isinstance(weight, (int, float)) or isinstance(weight, bool) or not 0 <= weight < float(
            "inf"):
        raise ValueError(f"config.reader_yaw must be a finite number >= 0, got {weight!r}")
    if weight and (len(orders) != option(config, "reader_points")
                   or any(not isinstance(n, (int, np.integer)) or n < 0 for n in orders)):
        raise ValueError(
            f"reader_yaw needs reader_yaw_orders: one int >= 0 per point "
            f"({option(config, 'reader_points')}), got {orders!r}"
        )
    lr = option(config, "reader_lr")
    if not isinstance(lr, (int, float)) or isinstance(lr, bool) or not 0 < lr < float("inf"):
        raise ValueError(f"config.reader_lr must be a finite number > 0, got {lr!r}")
    if option(config, "reader_relative") and state_dim(config) - goal_steps_dim(config) < 2:
        raise ValueError("reader_relative reads the readings from the effector: state_keys must "
                         "start with its (x, y) position")
    if (state_dim(config) - goal_steps_dim(config)) % 2:
        raise ValueError(
            f"the reader arch reads its state as (x, y) positions in metres: state_dim "
            f"{state_dim(config)} (without goal_steps) must be even"
        )


def _check_value_reader(config) -> None:
    mean, std = option(config, "reader_mean"), option(config, "reader_std")
    if not mean or len(mean) != len(std) or any(not v > 0 for v in std):
        raise ValueError(
            f"reader_values {list(option(config, 'reader_values'))} needs reader_mean and "
            f"reader_std of one length, std > 0 (train.policy measures them); got {len(mean)} "
            f"and {len(std)} values"
        )
    if layers.channels(config) % 3:
        raise ValueError(f"a value reader reads views of 3 channels; got {layers.channels(config)}")
    if option(config, "reader_pair") and config.kind == "language":
        raise ValueError("reader_pair reads an observation and a goal frame: not for the "
                         "language kind")


def _apply(params, config, images, condition, state, train=False, rng=None):
    """The normalised action in [-1, 1] (relative to the state where `action_relative`):
    [B, action_dim], or [B, chunk, action_dim] with chunk > 1."""
    return Policy(config).apply(
        {"params": params}, images, condition, state, train=train,
        rngs={"dropout": rng} if train else {},
    )  # [B, action_dim]


def origin(config, state):
    """What the head's zero means, in action units: the state's first action_dim values where
    `action_relative` (hold where you are), else 0 (no motion). [B, action_dim], or
    [B, 1, action_dim] with chunk > 1 (every action of a chunk is relative to the state at t)."""
    if option(config, "action_relative"):
        o = state[:, : config.action_dim]
        return o[:, None] if option(config, "chunk") > 1 else o
    return 0.0


def action_shape(config) -> tuple[int, ...]:
    """One example's action target: (action_dim,), or (chunk, action_dim) with chunk > 1."""
    k = option(config, "chunk")
    return (k, config.action_dim) if k > 1 else (config.action_dim,)


def init(config, rng) -> dict:
    """Parameters of the policy for `config` (a pytree)."""
    h, w = config.image_size
    images = jnp.zeros((1, h, w, layers.channels(config)), jnp.float32)  # [1, H, W, C]
    if config.kind == "language":
        condition = jnp.full((1, config.text_len), BOS, jnp.int32)  # [1, L]
    else:
        condition = images
    state = jnp.zeros((1, state_dim(config)), jnp.float32) if state_dim(config) else None
    _check_inputs(config, images, condition, state)
    # One compiled program instead of hundreds of eagerly dispatched ops.
    return jax.jit(lambda r: Policy(config).init(r, images, condition, state)["params"])(rng)


def loss(params, config, batch, rng, train: bool = True):
    """MSE on normalised actions ((action - origin) / action_scale, clipped to [-1, 1]).

    batch: image f32 [B, H, W, C] in [0, 1]; goal_image f32 [B, H, W, C] ("goal": the next plan
    frame, "inverse": x_{t+1}) or text int32 [B, L] ("language"); action f32 [B, action_dim] in
    metres (or radians), [B, chunk, action_dim] with chunk > 1 (`action_shape`); each of the
    config's `state_keys` [B, ...]. Returns (scalar, metrics).
    """
    cond_key = _condition_key(config)
    layers.check_keys(
        batch, ("image", cond_key, "action", *option(config, "state_keys")),
        f"batch for a {config.kind!r} policy",
    )
    state = stack_state(config, batch)
    _check_inputs(config, batch["image"], batch[cond_key], state)
    action = batch["action"]
    if jnp.shape(action) != (jnp.shape(batch["image"])[0], *action_shape(config)):
        raise ValueError(
            f"action: expected [B, {', '.join(map(str, action_shape(config)))}], got shape "
            f"{jnp.shape(action)}"
        )
    if aux_dim(config):
        pred, aux_pred = Policy(config).apply(
            {"params": params}, batch["image"], batch[cond_key], state, train=train, aux=True,
            rngs={"dropout": rng} if train else {},
        )
    else:
        pred = _apply(params, config, batch["image"], batch[cond_key], state, train, rng)
        aux_pred = None
    offset = action.astype(jnp.float32) - origin(config, state)
    target = jnp.clip(offset / config.action_scale, -1.0, 1.0)
    mse = jnp.mean((pred - target) ** 2)
    metrics = {
        "action_mse": mse,
        "action_mae_m": jnp.mean(jnp.abs(pred - target)) * config.action_scale,
    }
    total = mse
    if aux_pred is not None:
        layers.check_keys(
            batch, ("aux_target",), f"batch for a {config.kind!r} policy with aux_keys"
        )
        mean = jnp.asarray(option(config, "aux_mean"), jnp.float32)
        std = jnp.asarray(option(config, "aux_std"), jnp.float32)
        if jnp.shape(batch["aux_target"])[-1] != aux_dim(config):
            raise ValueError(
                f"aux_target: expected [B, {aux_dim(config)}], got {jnp.shape(batch['aux_target'])}"
            )
        aux_target = (batch["aux_target"] - mean) / std
        aux_mse = jnp.mean((aux_pred - aux_target) ** 2)
        metrics["aux_mse"] = aux_mse
        total = mse + option(config, "aux_weight") * aux_mse
    metrics["loss"] = total
    return total, metrics


def act(params, config, image, goal_image_or_tokens, state=None) -> jax.Array:
    """Action f32 [M, action_dim] (metres; the kitchen's joint targets in radians) for images
    [M, H, W, C] f32, goal images / tokens, and the state [M, state_dim] where the policy reads
    one (`stack_state`). With chunk > 1: the chunk's first action."""
    out = act_chunk(params, config, image, goal_image_or_tokens, state)
    return out[:, 0] if option(config, "chunk") > 1 else out


def act_chunk(params, config, image, goal_image_or_tokens, state=None) -> jax.Array:
    """As `act`, every action the head predicts: f32 [M, action_dim], or [M, chunk, action_dim]
    with chunk > 1 (u_t .. u_{t+chunk-1}, to be executed one after another)."""
    _check_inputs(config, image, goal_image_or_tokens, state)
    pred = _apply(params, config, image, goal_image_or_tokens, state)
    return origin(config, state) + pred * config.action_scale


def reader_loss(reader_params, config, batch, rng=None, train: bool = True):
    """The reader's training loss ("reader" arch): mean squared position error in board units.

    batch: image f32 [B, H, W, C] in [0, 1], target f32 [B, points, 2] metres (`reader_targets`);
    with `reader_yaw` also heading f32 [B, points, 2] and heading_mask f32 [B, points]
    (`reader_headings`), whose masked MSE joins the loss with that weight.
    Returns (scalar, metrics with the mean position error in metres)."""
    del rng, train
    if reads_values(config):
        layers.check_keys(batch, ("image", "target"), "batch for a policy's value reader")
        mean = jnp.asarray(option(config, "reader_mean"), jnp.float32)
        std = jnp.asarray(option(config, "reader_std"), jnp.float32)
        pred = reader_module(config).apply({"params": reader_params}, batch["image"])
        mse = jnp.mean((pred - (batch["target"] - mean) / std) ** 2)
        return mse, {"value_mse": mse, "value_mae": jnp.mean(jnp.abs(pred * std + mean
                                                                      - batch["target"]))}
    weight = float(option(config, "reader_yaw"))
    keys = ("image", "target", *(("heading", "heading_mask") if weight else ()))
    layers.check_keys(batch, keys, "batch for a policy's reader")
    centre, half = board_frame(config)
    out = reader_module(config).apply({"params": reader_params}, batch["image"],
                                      with_headings=bool(weight))
    pred = out[0] if weight else out  # [B, K, 2]
    mse = jnp.mean(((pred - batch["target"]) / half) ** 2)
    error = jnp.mean(jnp.linalg.norm(pred - batch["target"], axis=-1))
    metrics = {"position_mse": mse, "position_error_m": error}
    if not weight:
        return mse, metrics
    mask = batch["heading_mask"][..., None]  # [B, K, 1]
    heading_mse = jnp.sum(mask * (out[1] - batch["heading"]) ** 2) / (
        2 * jnp.maximum(jnp.sum(mask), 1.0))
    return mse + weight * heading_mse, metrics | {"heading_mse": heading_mse}


def head_loss(params, config, batch, rng, train: bool = True):
    """The "reader" arch's head trained on a frozen reader's readings: MSE on normalised actions,
    as `loss`, from batch["points"] f32 [B, F, points, 2] (metres; F = 2 frames, the
    observation's and the goal's, or 1 for the language kind) instead of images."""
    cond = ("text",) if config.kind == "language" else ()
    layers.check_keys(
        batch, ("points", "action", *cond, *option(config, "state_keys")),
        f"batch for a {config.kind!r} policy's head",
    )
    state = stack_state(config, batch)
    condition = batch["text"] if config.kind == "language" else None
    pred = Policy(config).apply(
        {"params": params}, None, condition, state, train=train, points=batch["points"],
        rngs={"dropout": rng} if train else {},
    )
    offset = batch["action"].astype(jnp.float32) - origin(config, state)
    target = jnp.clip(offset / config.action_scale, -1.0, 1.0)
    mse = jnp.mean((pred - target) ** 2)
    return mse, {
        "action_mse": mse,
        "action_mae_m": jnp.mean(jnp.abs(pred - target)) * config.action_scale,
        "loss": mse,
    }

"""Episode datasets: what a step holds, how a dataset is stored, and the training samplers.

One module per job:

  schema     `Domain` (what one scene's steps hold), `TABLETOP`, the split names, the format
             constants, and the checks every writer applies to an episode
  directory  a dataset directory: its completion marker, atomic writing, the overwrite rule
  rlds       the RLDS layout in tensorflow-datasets array_record files (`write_dataset`,
             `open_dataset`): the export that RLDS tooling reads
  flat       the "flat" layout and `FlatDataset`, every step of a split in memory (`write_flat`,
             `load_flat`): the training cache that needs only NumPy
  samplers   training examples drawn from a `FlatDataset`

Callers use the package (`from vlp_jax import data; data.load_flat(path)`), which re-exports
every public name, so where a function lives is the package's business. Nothing here imports
TensorFlow, and tensorflow-datasets and array_record are imported only inside the functions that
write or read the RLDS layout (`write_dataset`, `open_dataset`, `load_flat` on an RLDS dataset):
importing this package, or training on a flat dataset, loads neither.
"""

from vlp_jax.data.directory import check_writable, dataset_domain
from vlp_jax.data.flat import (
    FlatDataset,
    all_texts,
    flat_from_episodes,
    load_flat,
    views_on_channels,
    write_flat,
)
from vlp_jax.data.rlds import (
    EpisodeReader,
    episode_features,
    open_dataset,
    write_dataset,
    write_episodes,
)
from vlp_jax.data.samplers import (
    sample_goal_policy,
    sample_inverse,
    sample_language_policy,
    sample_video_clips,
    sample_vlm,
)
from vlp_jax.data.schema import (
    EVAL_SPLIT,
    MARKER,
    STORAGES,
    TABLETOP,
    TRAIN_SPLIT,
    VERSION,
    Domain,
    StateSpec,
)

__all__ = [
    "EVAL_SPLIT",
    "MARKER",
    "STORAGES",
    "TABLETOP",
    "TRAIN_SPLIT",
    "VERSION",
    "Domain",
    "EpisodeReader",
    "FlatDataset",
    "StateSpec",
    "all_texts",
    "check_writable",
    "dataset_domain",
    "episode_features",
    "flat_from_episodes",
    "load_flat",
    "open_dataset",
    "sample_goal_policy",
    "sample_inverse",
    "sample_language_policy",
    "sample_video_clips",
    "sample_vlm",
    "views_on_channels",
    "write_dataset",
    "write_episodes",
    "write_flat",
]

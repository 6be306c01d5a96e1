"""A dataset directory: its completion marker, its atomic writing and the rule for replacing it.

Both layouts (`rlds`, `flat`) are one directory written atomically, complete only once the marker
is in place:

    <path>/COMPLETE.json             completion marker: format, storage ("rlds" or "flat"), name,
                                     version, image shape, split sizes, and "domain"
                                     (`Domain.to_json`); a marker without a domain is `TABLETOP`
                                     (every dataset written before domains existed), one without
                                     a storage is "rlds"

What lies beside it is the layout's (see `rlds` and `flat`). Kept apart from both so that the
flat layout reads and writes markers without the module that imports tensorflow-datasets.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping

from vlp_jax import files
from vlp_jax.data.schema import _FORMAT, MARKER, STORAGES, TABLETOP, VERSION, Domain


def _write_marker(
    directory: str, name: str, storage: str, image_shape, domain: Domain, counts: Mapping,
    digests: Mapping | None = None,
) -> None:
    marker = {
        "format": _FORMAT,
        "storage": storage,
        "name": name,
        "version": VERSION,
        "image_shape": list(image_shape),
        "domain": domain.to_json(),
        "splits": counts,
    }
    if digests is not None:
        marker["digests"] = digests  # split -> array name -> files.array_digest
    files.save_json(os.path.join(directory, MARKER), marker)


@contextlib.contextmanager
def _atomic_directory(path: str | os.PathLike, overwrite: bool, wait: bool = False):
    """`files.atomic_directory` for a dataset: (absolute path, temporary sibling) under the
    writer lock `.<basename>.lock`; `path` must pass `check_writable(path, overwrite)` before the
    work and again before the swap. A write that fails (a full disk, a file-size limit) is an
    OSError naming the dataset, also where the array_record writer reports it as a
    RuntimeError."""
    path = os.path.abspath(os.fspath(path))
    try:
        with files.atomic_directory(
            path, what=f"dataset {path}", check=lambda p: check_writable(p, overwrite), wait=wait
        ) as paths:
            yield paths
    except (FileExistsError, files.LockedError):
        raise
    except OSError as e:
        raise OSError(f"writing the dataset {path} failed ({e}); nothing was written there, "
                      f"free some space and run again") from e
    except RuntimeError as e:
        reason = (str(e).strip().splitlines() or [""])[0]
        if "write" not in reason.lower():
            raise
        raise OSError(f"writing the dataset {path} failed ({reason[:300]}); nothing was "
                      f"written there, free some space and run again") from e


def check_writable(path: str | os.PathLike, overwrite: bool = False) -> None:
    """Raises FileExistsError unless `write_dataset` / `write_flat` may write `path` (absent, or
    under `overwrite` an empty directory or a complete dataset). Both writers check this
    themselves; a caller checks first to fail before spending time on the episodes."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.lexists(path):
        return
    if not overwrite:
        raise FileExistsError(
            f"dataset path {path} exists; pass overwrite=True (--overwrite) to replace it"
        )
    if os.path.isdir(path) and not os.path.islink(path):
        if not os.listdir(path):
            return
        try:
            _read_marker(path)
            return
        except ValueError:
            pass
    raise FileExistsError(
        f"refusing to overwrite {path}: it is neither an empty directory nor a complete dataset"
    )


def _read_marker(path: str) -> dict:
    """The marker of the dataset at `path`, checked; "image_shape" a tuple, "domain" a `Domain`
    (`TABLETOP` where none is recorded; "domain_recorded" says which), "splits" a dict of
    (episodes, steps)."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no dataset at {path}: the path does not exist")
    marker_path = os.path.join(path, MARKER)
    if not os.path.isfile(marker_path):
        raise ValueError(
            f"dataset at {path} is incomplete (half-written?) or not a dataset: no {MARKER}"
        )
    try:
        with open(marker_path) as f:
            marker = json.load(f)
        if marker["format"] != _FORMAT:
            raise ValueError(f"format {marker['format']}, expected {_FORMAT}")
        marker["domain_recorded"] = "domain" in marker
        marker["domain"] = Domain.from_json(marker["domain"]) if "domain" in marker else TABLETOP
        marker["image_shape"] = marker["domain"].check_image_shape(marker["image_shape"])
        marker.setdefault("storage", "rlds")
        if marker["storage"] not in STORAGES:
            raise ValueError(f"storage {marker['storage']!r}, expected one of {STORAGES}")
        splits = marker["splits"]
        marker["splits"] = {s: (int(c["episodes"]), int(c["steps"])) for s, c in splits.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"dataset marker {marker_path} is corrupt: {e}") from e
    return marker


def dataset_domain(path: str | os.PathLike) -> Domain:
    """The scene of the dataset at `path` (RLDS or flat), read from its marker."""
    return _read_marker(os.fspath(path))["domain"]

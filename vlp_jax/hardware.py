"""The one description of the machine that every table, report and benchmark prints."""

from __future__ import annotations

import os


def describe() -> str:
    """The first JAX device and the host's cores, e.g. 'cpu (cpu), 2 CPU cores' or
    'gpu (NVIDIA H100 80GB HBM3), 16 CPU cores'."""
    import jax

    device = jax.devices()[0]
    return f"{device.platform} ({device.device_kind}), {os.cpu_count()} CPU cores"


def devices() -> str:
    """How many JAX devices of which kind, e.g. '1x NVIDIA H100 80GB HBM3' or '8x cpu'."""
    import jax

    found = jax.devices()
    return f"{len(found)}x {found[0].device_kind}"

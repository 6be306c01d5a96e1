"""The physics stepping both scenes share: a control step on MJX (`physics_step`) and the same
step on MuJoCo's C engine (`CEngine`), each holding one control for a scene's substeps."""

from __future__ import annotations

import os

import jax
import mujoco
import numpy as np
from mujoco import mjx


def physics_step(sys: mjx.Model, data: mjx.Data, ctrl: jax.Array, n_substeps: int) -> mjx.Data:
    """One control step: `n_substeps` physics steps toward `ctrl` [nu], in a lax.scan."""
    data = data.replace(ctrl=ctrl)

    def substep(d, _):
        return mjx.step(sys, d), None

    data, _ = jax.lax.scan(substep, data, None, length=n_substeps)
    return data


class CEngine:
    """Batched stepping of an MJCF with MuJoCo's C engine (numpy in, numpy out).

    Each call runs `n_substeps` physics steps per world from (qpos, qvel) with a fixed control,
    over `num_threads` threads (`mujoco.rollout`; default: every core)."""

    def __init__(self, model: mujoco.MjModel, n_substeps: int, num_threads: int | None = None):
        from mujoco import rollout

        self._rollout = rollout
        self.model = model
        self.n_substeps = n_substeps
        self.num_threads = num_threads or max(1, os.cpu_count() or 1)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.num_threads)]
        self._nstate = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        # Where qpos and qvel sit in the full physics state, read off a probe with distinct values
        # rather than assumed from the state's documented order.
        probe = mujoco.MjData(self.model)
        probe.qpos[:] = np.arange(self.model.nq) + 1.0
        probe.qvel[:] = -(np.arange(self.model.nv) + 1.0)
        state = np.zeros(self._nstate)
        mujoco.mj_getState(self.model, probe, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self._qpos_idx = np.array([np.flatnonzero(state == v)[0] for v in probe.qpos])
        self._qvel_idx = np.array([np.flatnonzero(state == v)[0] for v in probe.qvel])

    def step(self, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray):
        """qpos [N, nq], qvel [N, nv], ctrl [N, nu] -> (qpos, qvel) after one control step."""
        n = qpos.shape[0]
        state = np.zeros((n, self._nstate))
        state[:, self._qpos_idx] = qpos
        state[:, self._qvel_idx] = qvel
        ctrl = np.repeat(np.asarray(ctrl, np.float64)[:, None, :], self.n_substeps, axis=1)
        out, _ = self._rollout.rollout(
            self.model, self._datas[: min(self.num_threads, n)], state, ctrl, nstep=self.n_substeps
        )
        last = out[:, -1]
        qpos, qvel = last[:, self._qpos_idx], last[:, self._qvel_idx]
        return qpos.astype(np.float32), qvel.astype(np.float32)

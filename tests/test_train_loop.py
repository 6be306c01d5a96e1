"""The shared training loop, sharding and checkpoint helpers, on a toy MLP regression.

Run as a script (`python tests/test_train_loop.py WORKDIR KILL_AT_STEP`) it trains the toy model
and SIGKILLs itself when asked for the batch of step KILL_AT_STEP: the resume test uses that to
interrupt a run for real.
"""

import glob
import json
import os
import shutil
import signal
import struct
import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from train import loop
from vlp_jax import checkpoint, files, sharding

IN_DIM = 4
TARGET_DIRECTION = np.array([0.5, -0.3, 0.2, 0.1], np.float32)  # [4]
EXTRAS = {"tokenizer": {"vocab": ["<pad>", "push", "block"]}}


def toy_config(**overrides) -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict(dict(
        num_steps=12, batch_size=16, lr=3e-2, warmup_steps=2, weight_decay=1e-4, grad_clip=1.0,
        ema_decay=0.9, log_every=2, eval_every=6, ckpt_every=3, keep_checkpoints=5, seed=0,
        hidden=32,
    ))
    config.update(overrides)
    return config


def init_fn(rng, hidden=32):
    k1, k2 = jax.random.split(rng)
    return {
        "w1": jax.random.normal(k1, (IN_DIM, hidden)) / np.sqrt(IN_DIM),  # [4, H]
        "b1": jnp.zeros((hidden,)),
        "w2": jax.random.normal(k2, (hidden, 1)) / np.sqrt(hidden),  # [H, 1]
        "b2": jnp.zeros((1,)),
    }


def predict(params, x):  # x: [B, 4] -> [B, 1]
    return jnp.tanh(x @ params["w1"] + params["b1"]) @ params["w2"] + params["b2"]


def loss_fn(params, batch, rng):
    # Input jitter makes the loss depend on the rng stream, so resumption must restore it.
    x = batch["x"] + 0.01 * jax.random.normal(rng, batch["x"].shape)
    mse = jnp.mean((predict(params, x) - batch["y"]) ** 2)
    return mse, {"mse": mse}


def batch_fn(np_rng, batch_size):
    x = np_rng.normal(size=(batch_size, IN_DIM)).astype(np.float32)  # [B, 4]
    y = np.sin(x @ TARGET_DIRECTION)[:, None].astype(np.float32)  # [B, 1]
    return {"x": x, "y": y}


def eval_fn(params, ema_params, step):
    batch = batch_fn(np.random.default_rng(1234), 64)
    mse = lambda p: float(jnp.mean((predict(p, batch["x"]) - batch["y"]) ** 2))
    return {"mse": mse(params), "ema_mse": mse(ema_params)}


def run(config, workdir, batch_fn=batch_fn):
    return loop.train_and_evaluate(
        config, workdir, init_fn=init_fn, loss_fn=loss_fn, batch_fn=batch_fn, eval_fn=eval_fn,
        extras=EXTRAS,
    )


def counting_batch_fn(on_step):
    """A batch_fn for a fresh run that calls `on_step(step, batch)` before returning a batch."""
    calls = []

    def fn(np_rng, batch_size):
        batch = batch_fn(np_rng, batch_size)
        on_step(len(calls), batch)
        calls.append(None)
        return batch

    return fn


def read_jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f]


def event_tags(logdir):
    """Scalar tags in the TFRecord event files under `logdir`."""
    from tensorboardX.proto import event_pb2

    tags = set()
    for path in glob.glob(os.path.join(logdir, "events.out.tfevents.*")):
        with open(path, "rb") as f:
            data = f.read()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset:offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
            tags.update(v.tag for v in event.summary.value)
            offset += 12 + length + 4
    return tags


def run_and_kill(workdir, step):
    """Runs this file as a script (see the module doc) on this checkout's packages."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir or "",
           "PYTHONPATH": root}
    return subprocess.run([sys.executable, __file__, workdir, str(step)], env=env,
                          capture_output=True, timeout=120, cwd=root)


def assert_trees_equal(a, b):
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("reference"))
    return workdir, run(toy_config(), workdir)


def test_loss_decreases_and_logs_are_written(reference):
    workdir, final = reference
    records = read_jsonl(os.path.join(workdir, "metrics.jsonl"))
    train = [r for r in records if "train/loss" in r]
    assert [r["step"] for r in train] == [2, 4, 6, 8, 10, 12]
    assert train[-1]["train/loss"] < 0.5 * train[0]["train/loss"]
    assert [r["step"] for r in records if "eval/mse" in r] == [6, 12]
    assert {"train/loss", "train/grad_norm", "train/lr", "eval/ema_mse"} <= event_tags(
        os.path.join(workdir, "tensorboard")
    )
    with open(os.path.join(workdir, "final_metrics.json")) as f:
        assert json.load(f) == final
    assert final["step"] == 12 and final["train/loss"] == train[-1]["train/loss"]
    assert final["samples_per_s"] > 0 and final["wall_s"] > 0 and "eval/mse" in final
    assert checkpoint.latest_step(os.path.join(workdir, "checkpoints")) == 12


def test_restore_params_gives_params_config_and_extras(reference, caplog):
    workdir, _ = reference
    with caplog.at_level("WARNING"):
        restored = checkpoint.restore_params(os.path.join(workdir, "checkpoints"))
    assert not caplog.records, [r.getMessage() for r in caplog.records]  # no optimiser notes
    assert restored.step == 12
    assert set(restored.state) == {"params", "ema_params"}
    assert restored.state["params"]["w1"].shape == (IN_DIM, 32)
    assert restored.config == toy_config().to_dict()
    assert restored.extras == EXTRAS
    assert len(restored.state["params"]["w1"].sharding.device_set) == 1


def test_restore_params_on_another_topology(reference):
    # Saved from conftest's fake devices, read by a process that sees one.
    code = (
        "import sys, numpy as np; from vlp_jax import checkpoint; "
        "r = checkpoint.restore_params(sys.argv[1]); "
        "print(r.step, float(np.asarray(r.state['params']['w1']).sum()))"
    )
    env = {**os.environ, "XLA_FLAGS": ""}
    ckpt_dir = os.path.join(reference[0], "checkpoints")
    proc = subprocess.run([sys.executable, "-c", code, ckpt_dir], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    w1 = checkpoint.restore_params(ckpt_dir).state["params"]["w1"]
    step, total = proc.stdout.split()
    assert int(step) == 12 and float(total) == pytest.approx(float(np.asarray(w1).sum()))


@pytest.mark.slow
def test_killed_run_resumes_to_identical_params(reference, tmp_path):
    ref_dir, ref_final = reference
    workdir = str(tmp_path / "killed")
    proc = run_and_kill(workdir, 8)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    ckpt_dir = os.path.join(workdir, "checkpoints")
    # The save at step 6 is asynchronous and may have died with the process; step 3 is final.
    assert checkpoint.latest_step(ckpt_dir) in (3, 6)

    final = run(toy_config(), workdir)
    assert final["step"] == 12 and final["train/loss"] == ref_final["train/loss"]
    resumed = checkpoint.restore_params(ckpt_dir)
    uninterrupted = checkpoint.restore_params(os.path.join(ref_dir, "checkpoints"))
    assert_trees_equal(resumed.state, uninterrupted.state)
    steps = [r["step"] for r in read_jsonl(os.path.join(workdir, "metrics.jsonl"))]
    assert steps == sorted(steps)  # records of the killed run past the resumed step are dropped


@pytest.mark.slow
def test_run_killed_before_its_first_checkpoint_starts_clean(tmp_path):
    workdir = str(tmp_path / "early")
    proc = run_and_kill(workdir, 2)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    assert checkpoint.latest_step(os.path.join(workdir, "checkpoints")) is None
    assert [r["step"] for r in read_jsonl(os.path.join(workdir, "metrics.jsonl"))] == [2]
    run(toy_config(), workdir)
    train = [r["step"] for r in read_jsonl(os.path.join(workdir, "metrics.jsonl"))
             if "train/loss" in r]
    assert train == [2, 4, 6, 8, 10, 12]  # the dead run's step-2 record is gone
    assert len(glob.glob(os.path.join(workdir, "tensorboard", "events.out.tfevents.*"))) == 1


def test_finished_run_rerun_writes_nothing(reference, tmp_path):
    workdir = shutil.copytree(reference[0], tmp_path / "finished")
    before = {name: (workdir / name).read_bytes()
              for name in ("metrics.jsonl", "final_metrics.json")}
    assert run(toy_config(), str(workdir)) == reference[1]
    assert before == {name: (workdir / name).read_bytes() for name in before}


def test_corrupt_newest_checkpoint_falls_back_to_the_previous_one(reference, tmp_path, capfd):
    ref_dir, ref_final = reference
    workdir = shutil.copytree(ref_dir, tmp_path / "corrupt")
    for path in glob.glob(str(workdir / "checkpoints" / "12" / "params" / "**"), recursive=True):
        if os.path.isfile(path):
            open(path, "w").close()
    with open(workdir / "metrics.jsonl", "a") as f:
        f.write('{"step": 12, "train/lo')  # and a torn last line
    capfd.readouterr()
    final = run(toy_config(), str(workdir))
    notes = [line for line in capfd.readouterr().err.splitlines() if "moved it to" in line]
    assert len(notes) == 1 and "checkpoints/12 is incomplete or corrupt" in notes[0]
    assert os.path.isdir(workdir / "checkpoints-set-aside" / "12")
    assert final["train/loss"] == ref_final["train/loss"]  # resumed at 9, exactly
    assert_trees_equal(
        checkpoint.restore_params(str(workdir / "checkpoints")).state,
        checkpoint.restore_params(os.path.join(ref_dir, "checkpoints")).state,
    )
    steps = [r["step"] for r in read_jsonl(workdir / "metrics.jsonl")]
    assert steps == sorted(steps) and steps.count(12) == 2  # one train, one eval record


def test_a_second_run_in_a_held_workdir_is_refused(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys; from vlp_jax import files\n"
         "with files.lock(sys.argv[1], what='w'):\n    print('held', flush=True); sys.stdin.read()",
         str(tmp_path / loop.LOCK_FILE)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert holder.stdout.readline().strip() == "held"
    try:
        with pytest.raises(files.LockedError,
                           match=f"training workdir {tmp_path} is in use .*pid {holder.pid}"):
            run(toy_config(), str(tmp_path))
        assert not os.path.exists(tmp_path / "metrics.jsonl")
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)


def test_sharded_step_matches_single_device():
    config = toy_config()
    tx, schedule = loop.make_optimizer(config)
    step_fn = loop.make_train_step(loss_fn, tx, schedule, config.ema_decay)
    state0 = loop.create_train_state(init_fn(jax.random.PRNGKey(0)), tx, jax.random.PRNGKey(1))
    host_batches = [batch_fn(np.random.default_rng(s), 16) for s in range(2)]

    def two_steps(devices, fsdp=False):
        mesh = sharding.make_mesh(devices)
        shardings = sharding.param_shardings(state0, mesh, fsdp=fsdp, min_fsdp_size=64)
        jitted = jax.jit(step_fn, in_shardings=(shardings, sharding.batch_sharding(mesh)),
                         out_shardings=(shardings, sharding.replicated(mesh)))
        state = jax.device_put(state0, shardings)
        for host_batch in host_batches:
            batch = sharding.shard_batch(host_batch, mesh)
            state, metrics = jitted(state, batch)
        return state, metrics, batch

    n = len(jax.devices())
    assert n >= 2  # conftest's fake devices
    sharded, sharded_metrics, batch = two_steps(jax.devices())
    assert len(batch["x"].sharding.device_set) == n
    fsdp, fsdp_metrics, _ = two_steps(jax.devices(), fsdp=True)
    assert fsdp.params["w1"].sharding.spec == jax.sharding.PartitionSpec(None, "data")  # [4, 32]
    assert fsdp.opt_state[1][0].mu["w1"].sharding.spec == fsdp.params["w1"].sharding.spec
    single, single_metrics, _ = two_steps(jax.devices()[:1])
    for other, other_metrics in ((sharded, sharded_metrics), (fsdp, fsdp_metrics)):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                     (other.params, other.ema_params, other_metrics["loss"]),
                     (single.params, single.ema_params, single_metrics["loss"]))
    assert int(sharded.step) == 2


def test_nonfinite_loss_raises_and_keeps_last_checkpoint(reference, tmp_path):
    ref_dir, _ = reference

    def poison(step, batch):
        if step == 7:
            batch["y"][0] = np.nan

    workdir = str(tmp_path / "nan")
    with pytest.raises(FloatingPointError, match=r"loss is nan at step 8.*step 6\)"):
        run(toy_config(), workdir, batch_fn=counting_batch_fn(poison))
    ckpt_dir = os.path.join(workdir, "checkpoints")
    assert checkpoint.latest_step(ckpt_dir) == 6
    assert not os.path.exists(os.path.join(workdir, "final_metrics.json"))
    kept = checkpoint.restore_params(ckpt_dir)
    assert_trees_equal(kept.state, checkpoint.restore_params(
        os.path.join(ref_dir, "checkpoints"), step=6).state)


def test_missing_empty_and_corrupt_checkpoints_raise(reference, tmp_path):
    ref_ckpt = os.path.join(reference[0], "checkpoints")
    with pytest.raises(checkpoint.CheckpointNotFoundError, match="does not exist"):
        checkpoint.restore_params(str(tmp_path / "absent"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(checkpoint.CheckpointNotFoundError, match="no finished checkpoint"):
        checkpoint.restore_params(str(tmp_path / "empty"))
    with pytest.raises(checkpoint.CheckpointNotFoundError, match="no checkpoint for step 5"):
        checkpoint.restore_params(ref_ckpt, step=5)

    truncated = shutil.copytree(ref_ckpt, tmp_path / "truncated")
    for path in glob.glob(str(truncated / "12" / "params" / "**"), recursive=True):
        if os.path.isfile(path):
            open(path, "w").close()
    with pytest.raises(checkpoint.CorruptCheckpointError, match="incomplete or corrupt"):
        checkpoint.restore_params(str(truncated))

    partial = shutil.copytree(ref_ckpt, tmp_path / "partial")
    shutil.rmtree(partial / "12" / "ema_params")
    with pytest.raises(checkpoint.CorruptCheckpointError, match="checkpoint at .*12 is incomplete"):
        checkpoint.restore_params(str(partial))


def test_resume_refuses_a_different_config(reference, tmp_path):
    workdir = shutil.copytree(reference[0], tmp_path / "resume")
    with pytest.raises(checkpoint.ConfigMismatchError, match=r"\['hidden', 'lr'\]"):
        run(toy_config(lr=1e-3, hidden=64), str(workdir))
    # Bookkeeping keys may change; the finished run is given back as it finished.
    final = run(toy_config(log_every=3), str(workdir))
    assert final == reference[1]
    assert checkpoint.config_diff(
        {"model": {"width": 1, "depth": 2}, "lr": 1.0, "dims": (1, 2)},
        {"model": {"width": 3, "depth": 2}, "lr": 1.0, "dims": [1, 2], "new": 0},
        ignore=("lr",),
    ) == ["model.width", "new"]


def test_shard_batch_and_fsdp_shardings(monkeypatch):
    mesh = sharding.make_mesh()
    n, odd = jax.device_count(), 2 * jax.device_count() + 1
    with pytest.raises(ValueError, match=f"batch size {odd} is not divisible by the {n} devices"):
        sharding.shard_batch({"x": np.zeros((odd, 3))}, mesh)
    with pytest.raises(ValueError, match="same leading"):
        sharding.shard_batch({"x": np.zeros((8, 3)), "y": np.zeros((16,))}, mesh)
    batch = sharding.shard_batch({"x": np.arange(48.0).reshape(16, 3)}, mesh)
    assert {s.data.shape for s in batch["x"].addressable_shards} == {(16 // n, 3)}
    np.testing.assert_array_equal(batch["x"], np.arange(48.0).reshape(16, 3))

    tree = {"big": jnp.zeros((12, 24)), "odd": jnp.zeros((7, 9)), "bias": jnp.zeros((24,))}
    fsdp = sharding.param_shardings(tree, mesh, fsdp=True, min_fsdp_size=50)
    assert fsdp["big"].spec == jax.sharding.PartitionSpec(None, "data")
    assert fsdp["odd"].spec == jax.sharding.PartitionSpec()  # no axis divisible by the 2 devices
    assert fsdp["bias"].spec == jax.sharding.PartitionSpec()  # below min_fsdp_size
    replicated = sharding.param_shardings(tree, mesh)
    assert all(s.spec == jax.sharding.PartitionSpec() for s in jax.tree.leaves(replicated))

    for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(var, raising=False)
    assert sharding.initialize_distributed() is False
    with pytest.raises(ValueError, match="coordinator"):
        sharding.initialize_distributed(num_processes=2)


def test_training_config_is_checked(tmp_path):
    with pytest.raises(ValueError, match="lacks required keys"):
        run(ml_collections.ConfigDict({"num_steps": 1}), str(tmp_path))
    n = jax.device_count()
    with pytest.raises(ValueError, match=f"batch size {n + 1} is not divisible by the {n} devices"):
        run(toy_config(batch_size=n + 1), str(tmp_path))


if __name__ == "__main__":
    workdir, kill_at_step = sys.argv[1], int(sys.argv[2])

    def kill(step, batch):
        if step == kill_at_step:
            os.kill(os.getpid(), signal.SIGKILL)

    run(toy_config(), workdir, batch_fn=counting_batch_fn(kill))

"""eval.waypoints: the perfect-localizer rows that bound what a plan's spacing allows."""

import json

import numpy as np
import pytest

from envs.tabletop.env import BatchEnv
from eval import waypoints


@pytest.mark.slow
def test_replay_is_the_expert_and_a_follower_steers_at_its_pusher(tmp_path):
    out = tmp_path / "w.json"
    res = waypoints.main(["--episodes", "2", "--spacings", "1", "--max-steps", "60", "--frames",
                          "2", "--stride", "5", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == res["rows"]
    rows = res["rows"]
    assert set(rows) == {"replay (the expert, replanned)", "waypoints every 1 steps"}
    env = BatchEnv("make_line", 2, "cpu", (24, 40), held_out_goals=True)
    start, _ = env.score(env.reset(waypoints.RESET_SEED))
    for name, cells in rows.items():
        c = cells["make_line"]
        assert c["n"] == 2 and 0.0 <= c["reward"] <= 100.0
        # 60 steps of the expert (or of steering at its pusher) line blocks up.
        assert c["reward"] > float(np.mean(start)) + 5.0, (name, c, start)
    # The replay executes the expert's own actions: the pusher ends where the expert's does.
    env.reset(waypoints.RESET_SEED)
    actions, positions = waypoints.expert_rollout(env, 10, seed=3)
    for t in range(10):
        obs, _, _ = env.step(actions[:, t])
    np.testing.assert_allclose(obs["effector_translation"], positions[:, -1], atol=1e-6)


@pytest.mark.slow
def test_the_state_oracle_trains_on_true_states_and_runs_the_plan_loop(tmp_path):
    """eval.state_oracle: the MLP on true states learns the expert's action (its error well under
    the zero action's after a short run) and runs the oracle_plan loop; the noisy-expert row with
    zero noise is the expert."""
    import configs as experiments
    from envs import generate
    from eval import state_oracle
    from vlp_jax import data

    c = experiments.load("tiny").data
    c.train_episodes, c.validation_episodes, c.batch_size, c.max_steps = 4, 1, 4, 600
    path = str(tmp_path / "d")
    generate.generate(c, path)
    ds = data.load_flat(path, "train", progress=False)
    _, act = state_oracle.train_mlp(ds, steps=300, spacing=5, seed=0, batch=256)
    t = np.arange(0, ds.num_steps - 6, 7)
    t = t[ds.episode_end[t] - t >= 5]
    b = ds.state["block_poses"][..., :2]
    x = state_oracle.features(b[t], ds.state["effector_translation"][t],
                              ds.state["effector_target"][t], b[t + 5],
                              ds.state["effector_translation"][t + 5], np.full(len(t), 5), 5)
    assert x.shape == (len(t), 57)
    err = np.abs(act(x) - ds.action[t]).mean()
    assert err < 0.7 * np.abs(ds.action[t]).mean(), err
    out = tmp_path / "o.json"
    res = state_oracle.main(["--data", path, "--steps", "20", "--episodes", "2", "--max-steps",
                             "100", "--noise", "0", "--reading-noise", "0", "0",
                             "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == res["rows"]
    env = BatchEnv("make_line", 2, "cpu", (24, 40), held_out_goals=True)
    start, _ = env.score(env.reset(state_oracle.RESET_SEED))
    cell = res["rows"]["expert, blocks read with 0 cm noise"]["make_line"]
    assert cell["n"] == 2 and cell["reward"] > float(np.mean(start)) + 5.0, (cell, start)
    exact = "state oracle reading the blocks with 0 cm and the goal's pusher with 0 cm noise"
    assert set(res["rows"]) == {"state oracle (MLP on true states)", exact,
                                "expert, blocks read with 0 cm noise"}
    # Reading with zero noise is reading the truth: the same episodes, step for step.
    same = lambda row: {t: (c["reward"], c["success"], c["mean_steps"])  # noqa: E731
                        for t, c in res["rows"][row].items()}
    assert same(exact) == same("state oracle (MLP on true states)")
    # The MLP's gain and direction on held-out expert pairs, as eval.follow measures a policy.
    assert len(res["follow"]) == 3
    assert all(np.isfinite(r["gain"]) and 0 <= r["agreement"] <= 1 for r in res["follow"].values())

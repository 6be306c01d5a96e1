"""eval.waypoints: the perfect-localizer rows that bound what a plan's spacing allows."""

import json

import numpy as np

from envs.tabletop.env import BatchEnv
from eval import waypoints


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

"""The habitat VLN-CE adapter against the real server, with a fake environment: an open floor
rendered as depth, one forward camera, actions executed exactly."""
import math
import os

import numpy as np

from lavira_client import NavigationClient, pb
from lavira_client.habitat_agent import (
    MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, LaviraVLNCEAgent, habitat_to_rep103,
    pose_from_gps_compass,
)

TARGET = os.environ.get("LAVIRA_TEST_GRPC", "127.0.0.1:50051")
W, H = 160, 120


class FakeEnv:
    """Agent on an infinite floor; depth normalised like habitat's VLN-CE sensor."""

    def __init__(self):
        self.x, self.y, self.yaw = 0.0, 0.0, 0.0
        f = W / 2.0
        v = (np.arange(H) + 0.5 - H / 2.0) / f
        rows = np.where(v > 1e-6, 0.88 / np.maximum(v, 1e-6), np.inf)
        depth = np.repeat(rows[:, None], W, axis=1)
        depth = np.clip(depth, 0.5, 5.0)
        self.depth = ((depth - 0.5) / 4.5).astype(np.float32)[:, :, None]

    def observations(self):
        return {"rgb": np.full((H, W, 3), 128, np.uint8), "depth": self.depth}

    def step(self, action):
        if action == MOVE_FORWARD:
            self.x += 0.25 * math.cos(self.yaw)
            self.y += 0.25 * math.sin(self.yaw)
        elif action == TURN_LEFT:
            self.yaw += math.radians(15)
        elif action == TURN_RIGHT:
            self.yaw -= math.radians(15)


def test_pose_conversion_from_habitat():
    # Identity rotation: habitat looks along -z, which is REP 103 +x.
    assert habitat_to_rep103((0, 0, 0), (1, 0, 0, 0)) == (0, 0, 0.0)
    # 90° left about +y: looking along -x_habitat = +y_rep, yaw +π/2.
    s = math.sqrt(0.5)
    x, y, yaw = habitat_to_rep103((1.0, 0.5, -2.0), (s, 0, s, 0))
    assert (x, y) == (2.0, -1.0)
    assert abs(yaw - math.pi / 2) < 1e-9


class HabitatSensors:
    """habitat-lab's episodic GPS (`[-z, x]` in the start frame) and compass (CCW yaw) for
    an agent moved in habitat's y-up frame, where the agent looks along -z."""

    def __init__(self):
        self.hx, self.hz, self.heading = 0.0, 0.0, 0.0

    def step(self, action):
        if action == MOVE_FORWARD:
            # Forward is -z at heading 0; heading turns counter-clockwise seen from above.
            self.hx += -0.25 * math.sin(self.heading)
            self.hz += -0.25 * math.cos(self.heading)
        elif action == TURN_LEFT:
            self.heading += math.radians(15)
        elif action == TURN_RIGHT:
            self.heading -= math.radians(15)

    def observations(self):
        return {"gps": np.array([-self.hz, self.hx], np.float32),
                "compass": np.array([self.heading], np.float32)}


def test_gps_and_compass_give_rep103_poses():
    sensors = HabitatSensors()
    script = [MOVE_FORWARD] * 4 + [TURN_LEFT] * 6 + [MOVE_FORWARD] * 4
    for a in script:
        sensors.step(a)
    o = sensors.observations()
    x, y, yaw = pose_from_gps_compass(o["gps"], o["compass"])
    # One metre forward, a quarter turn left, one metre forward: one metre ahead and one
    # to the left, facing left.
    assert abs(x - 1.0) < 1e-5 and abs(y - 1.0) < 1e-5, (x, y)
    assert abs(yaw - math.pi / 2) < 1e-5
    # The same turn to the right ends on the right (y < 0).
    sensors = HabitatSensors()
    for a in [MOVE_FORWARD] * 4 + [TURN_RIGHT] * 6 + [MOVE_FORWARD] * 4:
        sensors.step(a)
    o = sensors.observations()
    x, y, yaw = pose_from_gps_compass(o["gps"], o["compass"])
    assert abs(x - 1.0) < 1e-5 and abs(y + 1.0) < 1e-5, (x, y)
    assert abs(yaw + math.pi / 2) < 1e-5


def test_agent_runs_an_episode_to_stop():
    client = NavigationClient(TARGET, "dev-key")
    env = FakeEnv()
    agent = LaviraVLNCEAgent(client, width=W, height=H, pose_source=lambda: (env.x, env.y, env.yaw))
    agent.reset("walk forward twice and stop", model_user="habitat-ep-1", dataset="fake")
    actions = []
    for _ in range(200):
        action = agent.act(env.observations())["action"]
        assert action in (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)
        actions.append(action)
        if action == STOP:
            break
        env.step(action)
    assert actions[-1] == STOP, actions
    assert actions.count(MOVE_FORWARD) >= 4, actions
    assert env.x > 1.0, (env.x, env.y)
    ep = client.get_episode(agent.episode_id)
    assert ep.decisions == 3
    assert ep.config.model_user == "habitat-ep-1"
    assert dict(ep.config.labels) == {"dataset": "fake"}
    assert ep.created_at_unix_s > 1.6e9
    trace = client.trace(agent.episode_id)
    assert [d.action for d in trace.decisions] == [
        pb.DECISION_ACTION_NAVIGATE,
        pb.DECISION_ACTION_NAVIGATE,
        pb.DECISION_ACTION_STOP,
    ], trace
    assert {u.stage for d in trace.decisions for u in d.usage} == {
        pb.STAGE_LANGUAGE_ACTION,
        pb.STAGE_VISION_ACTION,
    }
    client.close()


def test_a_limit_ending_is_a_stop_and_says_so():
    client = NavigationClient(TARGET, "dev-key")
    env = FakeEnv()
    agent = LaviraVLNCEAgent(
        client, width=W, height=H, pose_source=lambda: (env.x, env.y, env.yaw), max_decisions=1
    )
    agent.reset("walk forward twice and stop", dataset="fake")
    for _ in range(200):
        action = agent.act(env.observations())["action"]
        if action == STOP:
            break
        env.step(action)
    assert action == STOP
    resp = agent.last_response
    assert resp.ended_by_limit and resp.end_reason == "max_decisions", resp
    assert resp.status == 4  # EPISODE_STATUS_FAILED
    assert agent.ended_by_limit and agent.end_reason == "max_decisions"
    # The robot moved on the one decision it had, and stops where it is.
    assert env.x > 1.0, (env.x, env.y)
    client.close()


def test_the_methods_stop_is_not_a_limit_ending():
    client = NavigationClient(TARGET, "dev-key")
    env = FakeEnv()
    agent = LaviraVLNCEAgent(client, width=W, height=H, pose_source=lambda: (env.x, env.y, env.yaw))
    agent.reset("walk forward twice and stop", dataset="fake")
    for _ in range(200):
        action = agent.act(env.observations())["action"]
        if action == STOP:
            break
        env.step(action)
    assert action == STOP
    assert not agent.ended_by_limit and agent.end_reason == "stop", agent.end_reason
    client.close()

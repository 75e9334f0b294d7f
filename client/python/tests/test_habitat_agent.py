"""The habitat VLN-CE adapter against the real server, with a fake environment: an open floor
rendered as depth, one forward camera, actions executed exactly."""
import math
import os

import numpy as np
import pytest

from lavira_client import NavigationClient, pb
from lavira_client.habitat_agent import (
    MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, LaviraVLNCEAgent, habitat_to_rep103,
    pose_from_gps_compass,
)

TARGET = os.environ.get("LAVIRA_TEST_GRPC", "127.0.0.1:50051")
W, H = 160, 120


class FakeEnv:
    """Agent on an infinite floor, seen by a camera with the adapter's defaults (R2R-CE's:
    79° HFOV, 0.88 m high, depth 0.1–5 m normalised as habitat does, 30° turns), at W × H."""

    def __init__(self):
        d = LaviraVLNCEAgent(None)
        self.hfov, self.height = d.hfov_deg, d.camera_height_m
        self.dmin, self.dmax = d.min_depth_m, d.max_depth_m
        self.step_m, self.turn = d.forward_step_m, math.radians(d.turn_angle_deg)
        self.x, self.y, self.yaw = 0.0, 0.0, 0.0
        f = (W / 2.0) / math.tan(math.radians(self.hfov) / 2.0)
        v = (np.arange(H) + 0.5 - H / 2.0) / f
        rows = np.where(v > 1e-6, self.height / np.maximum(v, 1e-6), np.inf)
        depth = np.repeat(rows[:, None], W, axis=1)
        depth = np.clip(depth, self.dmin, self.dmax)
        self.depth = ((depth - self.dmin) / (self.dmax - self.dmin)).astype(np.float32)[:, :, None]

    def observations(self):
        return {"rgb": np.full((H, W, 3), 128, np.uint8), "depth": self.depth}

    def step(self, action):
        if action == MOVE_FORWARD:
            self.x += self.step_m * math.cos(self.yaw)
            self.y += self.step_m * math.sin(self.yaw)
        elif action == TURN_LEFT:
            self.yaw += self.turn
        elif action == TURN_RIGHT:
            self.yaw -= self.turn


def test_defaults_are_r2r_ce_agent_and_sensors():
    a = LaviraVLNCEAgent(None)
    # The LaViRA authors' habitat task config for R2R-CE / RxR-CE.
    assert (a.width, a.height, a.hfov_deg) == (640, 480, 79.0)
    assert (a.min_depth_m, a.max_depth_m, a.depth_normalized) == (0.1, 5.0, True)
    assert (a.camera_height_m, a.radius_m) == (0.88, 0.1)
    assert (a.forward_step_m, a.turn_angle_deg) == (0.25, 30.0)
    # Normalised depth: metres = min + d·(max − min); the range ends are "no return".
    d = a._depth_metres(np.array([0.0, 0.5, 1.0, 0.2] + [0.5] * (640 * 480 - 4), np.float32))
    assert d.ravel()[:4].tolist() == pytest.approx([0.0, 2.55, 0.0, 1.08], abs=1e-5)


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

    def __init__(self, turn_deg=15.0):
        self.hx, self.hz, self.heading = 0.0, 0.0, 0.0
        self.turn = math.radians(turn_deg)

    def step(self, action):
        if action == MOVE_FORWARD:
            # Forward is -z at heading 0; heading turns counter-clockwise seen from above.
            self.hx += -0.25 * math.sin(self.heading)
            self.hz += -0.25 * math.cos(self.heading)
        elif action == TURN_LEFT:
            self.heading += self.turn
        elif action == TURN_RIGHT:
            self.heading -= self.turn

    def observations(self):
        return {"gps": np.array([-self.hz, self.hx], np.float32),
                "compass": np.array([self.heading], np.float32)}

    def agent_state(self):
        """Position (x, y, z) and rotation (w, x, y, z) about +y, as habitat-sim reports."""
        h = self.heading / 2.0
        return (self.hx, 0.0, self.hz), (math.cos(h), 0.0, math.sin(h), 0.0)


def test_every_pose_of_a_turn_and_move_script_is_rep103():
    # R2R-CE's 30° turns: a zig-zag whose REP 103 poses are integrated independently
    # (x forward, y left, yaw CCW) and compared after every action, through both the
    # sensor path and the raw agent state.
    sensors = HabitatSensors(turn_deg=30.0)
    x = y = yaw = 0.0
    script = [MOVE_FORWARD, TURN_LEFT, TURN_LEFT, MOVE_FORWARD, MOVE_FORWARD, TURN_RIGHT,
              TURN_RIGHT, TURN_RIGHT, TURN_RIGHT, MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD]
    for k, a in enumerate(script):
        sensors.step(a)
        if a == MOVE_FORWARD:
            x, y = x + 0.25 * math.cos(yaw), y + 0.25 * math.sin(yaw)
        elif a == TURN_LEFT:
            yaw += math.radians(30)
        elif a == TURN_RIGHT:
            yaw -= math.radians(30)
        o = sensors.observations()
        got = pose_from_gps_compass(o["gps"], o["compass"])
        assert got == pytest.approx((x, y, yaw), abs=1e-5), (k, got, (x, y, yaw))
        position, rotation = sensors.agent_state()
        raw = habitat_to_rep103(position, rotation)
        assert raw[:2] == pytest.approx((x, y), abs=1e-9), (k, raw)
        assert math.isclose(math.cos(raw[2] - yaw), 1.0, abs_tol=1e-9), (k, raw)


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


def test_the_paper_preset_reaches_the_episode():
    client = NavigationClient(TARGET, "dev-key")
    agent = LaviraVLNCEAgent(client, width=W, height=H, pose_source=lambda: (0.0, 0.0, 0.0), preset="paper")
    agent.reset("go to the kitchen")
    ep = client.get_episode(agent.episode_id)
    assert ep.config.preset == pb.METHOD_PRESET_PAPER
    assert ep.config.method.planner_may_stop is False
    assert ep.config.method.history_images == pb.HISTORY_IMAGES_ARRIVAL_AND_CHOSEN
    assert ep.config.method.language_action_sampling.max_output_tokens == 8192
    client.end_episode(agent.episode_id)
    with pytest.raises(ValueError):
        LaviraVLNCEAgent(client, preset="fast")
    client.close()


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
    # The adapter's R2R-CE agent reached the service.
    assert ep.config.robot.radius_m == pytest.approx(0.1)
    assert ep.config.robot.camera_height_m == pytest.approx(0.88)
    view = ep.config.rig.views[0]
    assert (view.hfov_deg, view.min_depth_m, view.max_depth_m) == pytest.approx((79.0, 0.1, 5.0))
    assert view.mount_height_m == pytest.approx(0.88)
    assert ep.config.command.turn_angle_deg == pytest.approx(30.0)
    assert ep.config.model_user == "habitat-ep-1"
    assert ep.config.preset == pb.METHOD_PRESET_LAVIRA, "the server's default preset"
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

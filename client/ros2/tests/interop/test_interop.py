"""lavira-ros2 against Eclipse Cyclone DDS: Cyclone plays the robot. It publishes the views
the built-in simulator renders (driven by the `sim_robot` example over a pipe), camera info
and odometry under ROS 2's topic and type names, subscribes to `cmd_vel`, applies each Twist
to the simulated robot, and runs an episode through the bridge and a real lavira-server to
its STOP. The same episode straight over gRPC is the baseline. Then the faults: a dropped
depth topic, an image of a wrong encoding, and the server killed mid-episode and restarted.

Every participant stays on loopback: Cyclone on `lo` with multicast off and 127.0.0.1 as its
only peer, the bridge with `only_networks = ["127.0.0.1"]`.

Binaries come from LAVIRA_TARGET_DIR (run-tests.sh builds them). Without cyclonedds the
module skips, unless LAVIRA_REQUIRE_CYCLONEDDS=1."""
import json
import math
import os
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request

import pytest

DOMAIN = 100 + os.getpid() % 100
os.environ.setdefault(
    "CYCLONEDDS_URI",
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/>"
    "</Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery>"
    "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>20</MaxAutoParticipantIndex>"
    "<Peers><Peer address='127.0.0.1'/></Peers></Discovery></Domain></CycloneDDS>",
)

try:
    from cyclonedds.core import Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    import ros_msgs as m
except ImportError as e:  # pragma: no cover - depends on the machine
    if os.environ.get("LAVIRA_REQUIRE_CYCLONEDDS") == "1":
        raise
    pytest.skip(f"cyclonedds is not installed ({e}): the ROS 2 interop test is skipped",
                allow_module_level=True)

TARGET = os.environ.get("LAVIRA_TARGET_DIR", os.path.join(os.path.dirname(__file__), "../../../../target/debug"))
SEED, INDEX = int(os.environ.get("LAVIRA_INTEROP_SEED", "3")), int(os.environ.get("LAVIRA_INTEROP_INDEX", "0"))
RELIABLE = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10),
               Policy.DataRepresentation(use_cdrv0_representation=True))
LATCHED = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(1),
              Policy.Durability.TransientLocal,
              Policy.DataRepresentation(use_cdrv0_representation=True))
COMMAND_TIMEOUT_S = 0.5


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def multicast_memberships():
    """The multicast groups joined on this machine (DDS's default is 239.255.0.1)."""
    try:
        with open("/proc/net/igmp") as f:
            return {line.split()[0] for line in f if line.startswith("\t\t\t\t")}
    except OSError:
        return set()


class Sim:
    """The sim_robot example: the simulated episode, its renderer and the oracle."""

    def __init__(self):
        self.proc = subprocess.Popen(
            [os.path.join(TARGET, "examples", "sim_robot"), "--seed", str(SEED), "--index", str(INDEX)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self.hello = self._line()

    def _line(self):
        line = self.proc.stdout.readline()
        assert line, "sim_robot exited"
        return json.loads(line)

    def ask(self, **req):
        self.proc.stdin.write((json.dumps(req) + "\n").encode())
        self.proc.stdin.flush()
        return self._line()

    def render(self):
        head = self.ask(cmd="render")
        frames = []
        for v in head["views"]:
            w, h = v["width"], v["height"]
            rgb = self.proc.stdout.read(w * h * 3)
            depth = self.proc.stdout.read(w * h * 2)
            frames.append((v["name"], w, h, rgb, depth))
        return head["pose"], frames

    def grid(self, server, episode_id):
        head = self.ask(cmd="map", server=server, episode_id=episode_id)
        head["cells"] = self.proc.stdout.read(head["cells"])
        return head

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


class Server:
    """lavira-server on fixed loopback ports (a restart comes back on the same ones)."""

    def __init__(self, oracle_url):
        self.dir = tempfile.mkdtemp(prefix="lavira-ros2-it-")
        self.grpc, self.http, self.admin = free_port(), free_port(), free_port()
        with open(os.path.join(self.dir, "config.toml"), "w") as f:
            f.write(f"""[profiles.oracle]
base_url = "{oracle_url}"
model = "oracle"
provider = "oracle"
box_format = "normalized_1000_xyxy"
[stages]
language_action = "oracle"
vision_action = "oracle"
""")
        self.url = f"http://127.0.0.1:{self.grpc}"
        self.proc = None
        self.start()

    def start(self):
        log = open(os.path.join(self.dir, "server.log"), "ab")
        self.proc = subprocess.Popen(
            [os.path.join(TARGET, "lavira-server"), "--config", os.path.join(self.dir, "config.toml"),
             "--grpc-addr", f"127.0.0.1:{self.grpc}", "--http-addr", f"127.0.0.1:{self.http}",
             "--admin-addr", f"127.0.0.1:{self.admin}", "--data-dir", self.dir],
            stdout=log, stderr=log)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{self.http}/healthz", timeout=1)
                return
            except OSError:
                assert self.proc.poll() is None, "lavira-server exited: " + self.log()
                time.sleep(0.1)
        raise AssertionError("lavira-server did not come up: " + self.log())

    def kill(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def log(self):
        with open(os.path.join(self.dir, "server.log"), errors="replace") as f:
            return f.read()[-4000:]

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=20)


class Bridge:
    """lavira-ros2 with a configuration of the robot's topics."""

    def __init__(self, server_url, hello):
        self.dir = tempfile.mkdtemp(prefix="lavira-ros2-bridge-")
        views = ""
        for v in hello["views"]:
            n = v["name"]
            views += f"""
[[views]]
name = "{n}"
colour_topic = "/camera/{n}/color/image_raw"
depth_topic = "/camera/{n}/depth/image_raw"
camera_info_topic = "/camera/{n}/color/camera_info"
yaw_offset_rad = {v["yaw_offset_rad"]!r}
mount_height_m = {v["mount_height_m"]!r}
"""
        self.config = os.path.join(self.dir, "bridge.toml")
        with open(self.config, "w") as f:
            f.write(f"""[server]
url = "{server_url}"
step_timeout_s = 30
reconnect_s = 0.3
[dds]
domain_id = {DOMAIN}
node_name = "lavira_bridge_it"
only_networks = ["127.0.0.1"]
sensor_qos = {{ reliability = "reliable", durability = "volatile", depth = 5 }}
[episode]
output = "cmd_vel"
rate_hz = 20
robot_radius_m = {hello["robot_radius_m"]!r}
control_period_s = {hello["control_period_s"]!r}
[pose]
source = "odometry"
topic = "/odom"
[pairing]
tolerance_s = 0.02
stale_after_s = 1.0
[commands]
timeout_s = {COMMAND_TIMEOUT_S}
[publish]
map_period_s = 1.0
{views}""")
        self.log_path = os.path.join(self.dir, "bridge.log")
        self.proc = subprocess.Popen(
            [os.path.join(TARGET, "lavira-ros2"), "--config", self.config],
            stdout=open(self.log_path, "ab"), stderr=subprocess.STDOUT,
            env={**os.environ, "RUST_LOG": "info,rustdds=error,ros2_client=warn", "NO_COLOR": "1"})

    def log(self):
        with open(self.log_path, errors="replace") as f:
            return f.read()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


class Robot:
    """The robot's side of ROS 2, in Cyclone DDS: cameras, odometry, instruction out;
    cmd_vel, status, map and path in."""

    def __init__(self, hello):
        self.dp = DomainParticipant(DOMAIN)
        self.hello = hello
        self.views = {}
        for v in hello["views"]:
            n = v["name"]
            self.views[n] = (
                self._writer(f"rt/camera/{n}/color/image_raw", m.Image),
                self._writer(f"rt/camera/{n}/depth/image_raw", m.Image),
                self._writer(f"rt/camera/{n}/color/camera_info", m.CameraInfo),
            )
        self.odom = self._writer("rt/odom", m.Odometry)
        self.instruction = self._writer("rt/lavira/instruction", m.String)
        self.lock = threading.Lock()
        self.twists, self.statuses, self.grids, self.paths = [], [], [], []
        self.readers = [
            (DataReader(self.dp, Topic(self.dp, "rt/cmd_vel", m.Twist), qos=RELIABLE), self.twists),
            (DataReader(self.dp, Topic(self.dp, "rt/lavira/status", m.String), qos=RELIABLE), self.statuses),
            (DataReader(self.dp, Topic(self.dp, "rt/lavira/map", m.OccupancyGrid), qos=LATCHED), self.grids),
            (DataReader(self.dp, Topic(self.dp, "rt/lavira/path", m.Path), qos=LATCHED), self.paths),
        ]
        self.running = True
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()
        self.clock = 1000.0

    def _writer(self, name, kind):
        return DataWriter(self.dp, Topic(self.dp, name, kind), qos=RELIABLE)

    def _poll(self):
        while self.running:
            for reader, sink in self.readers:
                for s in reader.take(N=64):
                    if not getattr(s, "sample_info", None) or s.sample_info.valid_data:
                        item = json.loads(s.data) if isinstance(s, m.String) else s
                        with self.lock:
                            sink.append((time.monotonic(), item))
            time.sleep(0.002)

    def publish(self, pose, frames, skip_depth=(), bad_colour=()):
        """One camera frame of every view and the odometry, all stamped alike."""
        self.clock += 0.2
        t = m.stamp(self.clock)
        self.publish_camera_info(t)
        for name, w, h, rgb, depth in frames:
            colour_w, depth_w, _ = self.views[name]
            encoding = "yuv422" if name in bad_colour else "rgb8"
            colour_w.write(m.Image(header=m.Header(stamp=t, frame_id=f"{name}_optical"), height=h, width=w,
                                   encoding=encoding, step=w * 3, data=rgb))
            if name not in skip_depth:
                depth_w.write(m.Image(header=m.Header(stamp=t, frame_id=f"{name}_optical"), height=h, width=w,
                                      encoding="16UC1", step=w * 2, data=depth))
        yaw = pose["yaw"]
        self.odom.write(m.Odometry(
            header=m.Header(stamp=t, frame_id="odom"), child_frame_id="base_link",
            pose=m.PoseWithCovariance(pose=m.Pose(
                position=m.Point(x=pose["x"], y=pose["y"]),
                orientation=m.Quaternion(z=math.sin(yaw / 2), w=math.cos(yaw / 2))))))
        return m.seconds(t)

    def publish_camera_info(self, t):
        """The pinhole intrinsics of a 90° camera, as the service derives them itself."""
        for v in self.hello["views"]:
            w, h = v["width"], v["height"]
            fx = (w / 2) / math.tan(math.radians(v["hfov_deg"]) / 2)
            self.views[v["name"]][2].write(m.CameraInfo(
                header=m.Header(stamp=t, frame_id=f"{v['name']}_optical"), width=w, height=h,
                distortion_model="plumb_bob", k=[fx, 0.0, w / 2, 0.0, fx, h / 2, 0.0, 0.0, 1.0]))

    def statuses_since(self, t0):
        with self.lock:
            return [s for (t, s) in self.statuses if t >= t0]

    def twists_since(self, t0):
        with self.lock:
            return [(t, tw) for (t, tw) in self.twists if t >= t0]

    def wait_for(self, predicate, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = predicate()
            if found:
                return found
            time.sleep(0.01)
        return None

    def start_episode(self, instruction, timeout=60):
        """Publishes the instruction until the bridge reports the episode it started."""
        t0 = time.monotonic()
        deadline = t0 + timeout
        while time.monotonic() < deadline:
            self.publish_camera_info(m.stamp(self.clock))
            self.instruction.write(m.String(data=instruction))
            st = self.wait_for(lambda: [s for s in self.statuses_since(t0)
                                        if s.get("state") == "driving" and s.get("episode_id")], 0.5)
            if st:
                return st[-1]["episode_id"]
        raise AssertionError(f"the bridge started no episode; statuses: {self.statuses[-3:]}")

    def step(self, sim, wait_s, **faults):
        """Publishes the views at the robot's pose until an answer to one of them comes,
        then applies it: the Twist received on cmd_vel (checked against the status) moves
        the simulated robot for the control period. Returns the status."""
        pose, frames = sim.render()
        stamps, t0 = set(), time.monotonic()
        while True:
            stamps.add(round(self.publish(pose, frames, **faults), 6))
            answer = self.wait_for(lambda: [s for s in self.statuses_since(t0)
                                            if s.get("stamp") is not None and round(s["stamp"], 6) in stamps], wait_s)
            if answer:
                break
        st = answer[0]
        if st["command"] == "move":
            want = (st["linear_mps"], st["angular_radps"])
            got = self.wait_for(lambda: [tw for _, tw in self.twists_since(t0)
                                         if (tw.linear.x, tw.angular.z) == want], 5)
            assert got, f"no Twist {want} on cmd_vel for {st}"
            tw = got[0]
            sim.ask(cmd="velocity", linear=tw.linear.x, angular=tw.angular.z,
                    duration=self.hello["control_period_s"])
        return st

    def drive(self, sim, wait_s=20, max_steps=3000):
        for _ in range(max_steps):
            st = self.step(sim, wait_s)
            if st["state"] == "ended" or st["command"] == "stop":
                return st
        raise AssertionError("no STOP")

    def close(self):
        self.running = False
        self.thread.join(timeout=5)


@pytest.fixture(scope="module")
def world():
    before = multicast_memberships()
    sim = Sim()
    server = Server(sim.hello["oracle_url"])
    bridge = Bridge(server.url, sim.hello)
    robot = Robot(sim.hello)
    yield sim, server, bridge, robot, before
    robot.close()
    bridge.stop()
    server.stop()
    sim.close()


def test_an_episode_over_ros2_matches_the_same_episode_over_grpc(world):
    sim, server, bridge, robot, before = world
    baseline = sim.ask(cmd="baseline", server=server.url)
    episode_id = robot.start_episode(sim.hello["instruction"])
    sim.ask(cmd="reset", user=episode_id)
    end = robot.drive(sim)
    sim.ask(cmd="stop")
    ros = sim.ask(cmd="metrics")
    print(f"gRPC: success {baseline['success']} NE {baseline['ne']} steps {baseline['service_steps']}; "
          f"ROS 2: success {ros['success']} NE {ros['ne']} steps {end['step']}")
    assert end["episode_status"] in ("stopped", "failed"), end
    assert ros["success"] == baseline["success"], (ros, baseline)
    # Same images, same poses (through a quaternion and back), same answers: the same walk.
    assert end["step"] == baseline["service_steps"], (end, baseline)
    assert abs(ros["ne"] - baseline["ne"]) < 0.05, (ros, baseline)
    # The robot got a zero Twist when the episode ended.
    zeros = robot.wait_for(lambda: [tw for _, tw in robot.twists[-3:] if tw.linear.x == 0 and tw.angular.z == 0], 2)
    assert zeros, "no zero Twist at the end"

    # The map and the path on DDS are the service's.
    service = sim.grid(server.url, episode_id)
    def latest_grid():
        with robot.lock:
            g = robot.grids[-1][1] if robot.grids else None
        if g is not None and g.info.width == service["width"] and len(g.data) == len(service["cells"]):
            return g
        return None
    grid = robot.wait_for(latest_grid, 10)
    assert grid is not None, "no OccupancyGrid matching the service's map size"
    assert grid.header.frame_id == "odom"
    assert (grid.info.width, grid.info.height) == (service["width"], service["height"])
    assert abs(grid.info.resolution - service["resolution"]) < 1e-6
    assert abs(grid.info.origin.position.x - service["origin"][0]) < 1e-9
    assert abs(grid.info.origin.position.y - service["origin"][1]) < 1e-9
    cells = [c - 256 if c > 127 else c for c in service["cells"]]
    assert list(grid.data) == cells, "the grid's cells differ from the service's"
    assert {0, 100} <= set(cells), "an explored map has free and occupied cells"
    with robot.lock:
        paths = [p for _, p in robot.paths]
    assert any(len(p.poses) > 1 for p in paths), "no planned path was published"
    last = [(p.pose.position.x, p.pose.position.y) for p in paths[-1].poses]
    assert last == [tuple(p) for p in service["path"]], "the last Path is not the service's"
    # Nothing joined a multicast group: discovery and data went by unicast on loopback.
    assert multicast_memberships() <= before, multicast_memberships() - before


def test_faults_hold_the_robot_and_the_episode_resumes(world):
    sim, server, bridge, robot, _ = world
    baseline_success = sim.ask(cmd="metrics")["success"]
    episode_id = robot.start_episode(sim.hello["instruction"] + " ")
    sim.ask(cmd="reset", user=episode_id)
    for _ in range(4):
        robot.step(sim, wait_s=20)
    observed = sim.ask(cmd="episode", server=server.url, episode_id=episode_id)["observations"]

    # 1. The back camera's depth stops: the node says so and holds the robot.
    pose, frames = sim.render()
    t0 = time.monotonic()
    for _ in range(12):
        robot.publish(pose, frames, skip_depth=("back",))
        time.sleep(0.2)
    said = [s for s in robot.statuses_since(t0) if s.get("state") == "waiting_for_sensors"]
    assert said, "no waiting_for_sensors status"
    assert "view back depth (/camera/back/depth/image_raw): stale" in said[-1]["message"], said[-1]
    assert "view back depth (/camera/back/depth/image_raw): stale" in bridge.log()
    assert "holding the robot" in bridge.log()
    assert any(tw.linear.x == 0 and tw.angular.z == 0 for _, tw in robot.twists_since(t0)), "not held"
    assert not [s for s in robot.statuses_since(t0) if s.get("state") == "driving" and s.get("step")]
    assert sim.ask(cmd="episode", server=server.url, episode_id=episode_id)["observations"] == observed
    robot.step(sim, wait_s=20)

    # 2. A colour image of a wrong encoding: a clear error, nothing sent.
    observed = sim.ask(cmd="episode", server=server.url, episode_id=episode_id)["observations"]
    pose, frames = sim.render()
    t0 = time.monotonic()
    robot.publish(pose, frames, bad_colour=("front",))
    bad = robot.wait_for(lambda: [s for s in robot.statuses_since(t0) if s.get("state") == "bad_input"], 5)
    assert bad, "no bad_input status"
    assert 'view front colour image: encoding "yuv422"' in bad[-1]["message"], bad[-1]
    assert 'encoding \\"yuv422\\" is not a colour encoding' in bridge.log() or \
        'encoding "yuv422" is not a colour encoding' in bridge.log()
    time.sleep(0.5)
    assert sim.ask(cmd="episode", server=server.url, episode_id=episode_id)["observations"] == observed
    robot.step(sim, wait_s=20)

    # 3. The server dies mid-episode: a zero Twist within the timeout, then the episode
    # goes on after the restart, the lost observation sent again with its sequence.
    pose, frames = sim.render()
    robot.publish(pose, frames)
    server.kill()
    killed = time.monotonic()
    for _ in range(10):
        robot.publish(pose, frames)
        time.sleep(0.2)
    zeros = [t for t, tw in robot.twists_since(killed) if tw.linear.x == 0 and tw.angular.z == 0]
    assert zeros and zeros[0] - killed <= COMMAND_TIMEOUT_S + 0.3, (zeros[:1], killed)
    assert robot.wait_for(lambda: [s for s in robot.statuses_since(killed) if s.get("state") == "unreachable"], 2)
    server.start()
    end = robot.drive(sim, wait_s=2)
    assert "sending observation" in bridge.log() and "again" in bridge.log()
    sim.ask(cmd="stop")
    ros = sim.ask(cmd="metrics")
    assert end["episode_status"] in ("stopped", "failed"), end
    assert ros["success"] == baseline_success, ros

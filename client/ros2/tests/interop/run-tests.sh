#!/usr/bin/env bash
# The Cyclone DDS interop test of lavira-ros2: builds the server, the bridge and the simulated
# robot, installs PyPI's cyclonedds (it ships its own library) in a virtualenv, and runs the
# Python test. Without cyclonedds (no network, no wheel for this machine) it skips with a
# message, unless LAVIRA_REQUIRE_CYCLONEDDS=1 makes that a failure.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../../../.." && pwd)
venv="${LAVIRA_ROS2_VENV:-$root/target/ros2-venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
if ! "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$here/requirements.txt"; then
  if [ "${LAVIRA_REQUIRE_CYCLONEDDS:-}" = "1" ]; then
    echo "lavira-ros2 interop: installing cyclonedds failed and LAVIRA_REQUIRE_CYCLONEDDS=1" >&2
    exit 1
  fi
  echo "lavira-ros2 interop: cyclonedds could not be installed; the test is skipped"
  exit 0
fi
cd "$root"
cargo build -q -p lavira-server --bin lavira-server
cargo build -q -p lavira-ros2 --bin lavira-ros2 --example sim_robot
# Only loopback, only unicast: Cyclone on `lo` with multicast off and 127.0.0.1 as its peer.
export CYCLONEDDS_URI="<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>20</MaxAutoParticipantIndex><Peers><Peer address='127.0.0.1'/></Peers></Discovery></Domain></CycloneDDS>"
export LAVIRA_TARGET_DIR="$root/target/debug"
cd "$here"
"$venv/bin/python" -m pytest -q -s -p no:cacheprovider test_interop.py "$@"

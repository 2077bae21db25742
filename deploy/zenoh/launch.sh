#!/bin/bash
# Start a swarm run across hosts over Zenoh: the world here, robots on others by ssh.
#
#   deploy/zenoh/launch.sh SCENARIO.toml HOST_FOR_ROBOT_0 HOST_FOR_ROBOT_1 ...
#
# One host per robot, in robot order (a host may appear several times). Every host needs the
# same build of swarm at $SWARM (the world refuses a robot of another version) and passwordless
# ssh from here. The world listens on $LISTEN (default: this host's first address, port 7447);
# open that TCP port between the hosts. The run directory is written here, under runs/.
# TLS: set TLS_CERT and TLS_KEY (the world's certificate and key, PEM) and TLS_CA (the authority,
# PEM, at the same path on every robot's host); the link is then QUIC, so open the port for UDP.
set -euo pipefail
SCENARIO=${1:?usage: launch.sh SCENARIO.toml HOST...}
shift
SWARM=${SWARM:-target/release/swarm}
ADDR=${ADDR:-$(hostname -I | awk '{print $1}')}
PORT=${PORT:-7447}
KEY=${KEY:-$(head -c 8 /dev/urandom | od -An -tx1 | tr -d ' \n')}
WORLD_TLS=()
AGENT_TLS=""
if [ -n "${TLS_CERT:-}" ]; then
  LISTEN=${LISTEN:-quic/$ADDR:$PORT}
  WORLD_TLS=(--tls-cert "$TLS_CERT" --tls-key "${TLS_KEY:?TLS_KEY is needed with TLS_CERT}")
  AGENT_TLS="--tls-ca ${TLS_CA:?TLS_CA is needed with TLS_CERT}"
fi
LISTEN=${LISTEN:-tcp/$ADDR:$PORT}

"$SWARM" world "$SCENARIO" --transport zenoh --listen "$LISTEN" --key "$KEY" "${WORLD_TLS[@]}" &
world=$!
# On exit, stop the world and the robots' ssh sessions (their remote processes end with them).
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT
id=0
for host in "$@"; do
  # The robot learns everything else (the resolved scenario) from the world when it joins.
  ssh -o BatchMode=yes "$host" "cd '$(pwd)' && exec $SWARM agent --id $id --transport zenoh --connect $LISTEN --key $KEY $AGENT_TLS" \
    > "robot-$id.log" 2>&1 &
  id=$((id + 1))
done
wait $world

#!/usr/bin/env bash
# Run a command with DDS confined to this machine and a ROS domain of its own.
# Every process that may create an rclpy context (tests, demo, benchmarks, CI)
# goes through here: Fast DDS must never send discovery traffic off the machine.
#
# The domain: LIE_REGISTRATION_DOMAIN_ID if set, else the caller's
# ROS_DOMAIN_ID (so two terminals that export the same id meet), else one of
# this process's own (1..100).  Discovery is LOCALHOST whatever the caller set.
set -euo pipefail
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_STATIC_PEERS=""
if [ -n "${LIE_REGISTRATION_DOMAIN_ID:-}" ]; then
  export ROS_DOMAIN_ID="$LIE_REGISTRATION_DOMAIN_ID"
elif [ -z "${ROS_DOMAIN_ID:-}" ]; then
  export ROS_DOMAIN_ID="$(( $$ % 100 + 1 ))"
fi
case "$ROS_DOMAIN_ID" in
  ''|*[!0-9]*) echo "ros_env.sh: ROS_DOMAIN_ID must be a number 0..232, got '$ROS_DOMAIN_ID'" >&2; exit 2 ;;
esac
if [ "$ROS_DOMAIN_ID" -gt 232 ]; then
  echo "ros_env.sh: ROS_DOMAIN_ID must be 0..232, got $ROS_DOMAIN_ID" >&2; exit 2
fi
# Large point clouds need a bigger shared-memory segment; UDP stays on the
# loopback interface (tools/fastdds_loopback.xml), whatever profile the caller
# exported (the installed config/fastdds_large_data.xml is not confined).
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export FASTRTPS_DEFAULT_PROFILES_FILE="$here/tools/fastdds_loopback.xml"
exec "$@"

#!/usr/bin/env bash
# Run a command with DDS confined to this machine and a ROS domain of its own.
# Every process that may create an rclpy context (tests, demo, benchmarks, CI)
# goes through here: Fast DDS must never send discovery traffic off the machine.
set -euo pipefail
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_STATIC_PEERS=""
# A domain id of this process's own (1..100), unless the caller chose one.
export ROS_DOMAIN_ID="${LIE_REGISTRATION_DOMAIN_ID:-$(( $$ % 100 + 1 ))}"
# Large point clouds need a bigger shared-memory segment (see the profile).
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$here/config/fastdds_large_data.xml}"
exec "$@"

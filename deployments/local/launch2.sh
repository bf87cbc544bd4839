#!/usr/bin/env bash
# Two agents on this machine (see launch.sh for the environment knobs).
exec "$(dirname "$0")/launch.sh" 2 "$@"

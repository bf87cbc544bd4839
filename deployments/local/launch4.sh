#!/usr/bin/env bash
# Four agents on this machine in a synthetic apartment (see launch.sh).
exec "$(dirname "$0")/launch.sh" 4 "$@"

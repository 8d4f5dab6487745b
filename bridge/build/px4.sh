#!/usr/bin/env bash
# Build PX4 SITL (px4_sitl_default) from public PX4 source, outside this repository.
#
#   bridge/build/px4.sh [SRC]      (or: make px4 [SRC=folder])
#
# SRC is a PX4-Autopilot source folder (a git checkout, with its tags: PX4 takes its
# version from `git describe`). Without it, PX4_GIT (default
# https://github.com/PX4/PX4-Autopilot.git) is cloned at PX4_REF (default 5eab16c17c,
# v1.17.0-alpha1 + 91, the version this project's parameter files are tuned on) into
# OUT/px4. OUT defaults to ~/.cache/sitl-autopilots. Only the submodules a SITL build
# needs are cloned, from their upstream repositories at the commits the tree pins; the
# Gazebo, micro-XRCE-DDS and gyro-FFT modules are turned off in the SITL board so that
# nothing else is needed. GIT_MIRROR: see common.sh. Prints PX4_BUILD=<build folder> last.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
. "$here/common.sh"

if [ $# -ge 1 ] && [ -n "$1" ]; then
    src=$(cd "$1" && pwd) || die "no source folder $1"
    [ -f "$src/boards/px4/sitl/default.px4board" ] || die "$src is not a PX4-Autopilot source folder"
else
    src=$OUT/px4
    clone_source "${PX4_GIT:-$(repo_url PX4/PX4-Autopilot)}" "${PX4_REF:-5eab16c17c}" "$src"
fi
log "PX4 source $src at $(git -C "$src" describe --tags --always)"

submodule "$src" src/modules/mavlink/mavlink mavlink/mavlink
submodule "$src/src/modules/mavlink/mavlink" pymavlink ArduPilot/pymavlink
submodule "$src" src/drivers/gps/devices PX4/PX4-GPSDrivers
submodule "$src" src/lib/events/libevents mavlink/libevents
submodule "$src" src/lib/heatshrink/heatshrink PX4/heatshrink

board=$src/boards/px4/sitl/default.px4board
for module in UXRCE_DDS_CLIENT GYRO_FFT SIMULATION_GZ_MSGS SIMULATION_GZ_BRIDGE SIMULATION_GZ_PLUGINS; do
    sed -i "s/^CONFIG_MODULES_$module=y$/CONFIG_MODULES_$module=n/" "$board"
done

bin=$(python_env "$OUT/venv-px4" empy==3.3.4 pyros-genmsg jinja2 kconfiglib jsonschema pyyaml future packaging numpy toml setuptools)
export PATH="$bin:$PATH"

cd "$src"
log "building px4_sitl_default (about 3 minutes on 2 cores)"
GIT_SUBMODULES_ARE_EVIL=1 make px4_sitl_default >&2
[ -x "$src/build/px4_sitl_default/bin/px4" ] || die "the build finished without build/px4_sitl_default/bin/px4"
echo "PX4_BUILD=$src/build/px4_sitl_default"

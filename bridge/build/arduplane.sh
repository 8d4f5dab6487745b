#!/usr/bin/env bash
# Build ArduPlane SITL from public ArduPilot source, outside this repository.
#
#   bridge/build/arduplane.sh [SRC]      (or: make arduplane [SRC=folder])
#
# SRC is an ArduPilot source folder (a git checkout). Without it, ARDUPILOT_GIT
# (default https://github.com/ArduPilot/ardupilot.git) is cloned at ARDUPILOT_REF
# (default 90700977c5, ArduPilot master of 2025-07-21, the version this project's
# parameter files are tuned on) into OUT/ardupilot. OUT defaults to ~/.cache/sitl-autopilots.
# The submodules waf is built with are cloned from their upstream repositories at the
# commits the source tree pins, whatever its .gitmodules says. GIT_MIRROR: see common.sh.
# Prints ARDUPLANE=<binary> last.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
. "$here/common.sh"

if [ $# -ge 1 ] && [ -n "$1" ]; then
    src=$(cd "$1" && pwd) || die "no source folder $1"
    [ -f "$src/waf" ] && [ -d "$src/ArduPlane" ] || die "$src is not an ArduPilot source folder (no waf, no ArduPlane/)"
else
    src=$OUT/ardupilot
    clone_source "${ARDUPILOT_GIT:-$(repo_url ArduPilot/ardupilot)}" "${ARDUPILOT_REF:-90700977c5}" "$src"
fi
log "ArduPilot source $src at $(git -C "$src" rev-parse --short HEAD)"

submodule "$src" modules/waf ArduPilot/waf
submodule "$src" modules/mavlink ArduPilot/mavlink
submodule "$src/modules/mavlink" pymavlink ArduPilot/pymavlink
submodule "$src" modules/littlefs ArduPilot/littlefs
submodule "$src" modules/DroneCAN/DSDL dronecan/DSDL
submodule "$src" modules/DroneCAN/dronecan_dsdlc dronecan/dronecan_dsdlc
submodule "$src" modules/DroneCAN/libcanard dronecan/libcanard
submodule "$src" modules/DroneCAN/pydronecan dronecan/pydronecan

bin=$(python_env "$OUT/venv-ardupilot" empy==3.3.4 pexpect future dronecan lxml pymavlink setuptools)
export PATH="$bin:$PATH"

cd "$src"
log "configuring (sitl board)"
python ./waf configure --board sitl --disable-tests --no-submodule-update --disable-networking >&2
log "building ArduPlane (5-15 minutes on 2 cores)"
python ./waf plane >&2
binary=$src/build/sitl/bin/arduplane
[ -x "$binary" ] || die "the build finished without $binary"
echo "ARDUPLANE=$binary"

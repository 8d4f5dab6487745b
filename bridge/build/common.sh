# Shared helpers for the autopilot build scripts (sourced, not run).
#
# Environment:
#   OUT         the work folder (clones, build Python environments); default
#               ~/.cache/sitl-autopilots
#   GIT_MIRROR  optional folder of local git mirrors; a repository github.com/OWNER/NAME
#               is taken from GIT_MIRROR/OWNER+NAME/repo or GIT_MIRROR/OWNER/NAME.git
#               when one exists, else cloned from GitHub.

set -euo pipefail

OUT=${OUT:-$HOME/.cache/sitl-autopilots}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)

log() { printf 'build: %s\n' "$*" >&2; }
die() { printf 'build: error: %s\n' "$*" >&2; exit 1; }

# repo_url OWNER/NAME: the mirror of that GitHub repository if there is one, else GitHub.
repo_url() {
    local owner=${1%%/*} name=${1#*/}
    if [ -n "${GIT_MIRROR:-}" ]; then
        for cand in "$GIT_MIRROR/$owner+$name/repo" "$GIT_MIRROR/$owner/$name.git"; do
            if [ -d "$cand" ]; then printf '%s\n' "$cand"; return; fi
        done
    fi
    printf 'https://github.com/%s.git\n' "$1"
}

# skip_missing_blobs FOLDER COMMIT: a partial mirror may lack some blobs (images,
# prebuilt firmware libraries). Leave those files out of the checkout through a
# sparse-checkout list, and say which, so that the checkout of everything else succeeds.
skip_missing_blobs() {
    local folder=$1 commit=$2 gitdir missing
    gitdir=$(git -C "$folder" rev-parse --absolute-git-dir)
    missing=$(git -C "$folder" ls-tree -r "$commit" | awk '$1 != "160000" {print $3, $4}' |
        while read -r sha path; do
            git -C "$folder" cat-file -e "$sha" 2>/dev/null || printf '%s\n' "$path"
        done)
    [ -z "$missing" ] && return 0
    log "$(printf '%s\n' "$missing" | wc -l) files absent from the source repository, left out:"
    printf '  %s\n' $missing >&2
    { echo '/*'; printf '!/%s\n' $missing; } > "$gitdir/info/sparse-checkout"
    git -C "$folder" config core.sparseCheckout true
}

# clone_source URL REF FOLDER: FOLDER checked out at REF (kept if already there).
clone_source() {
    local url=$1 ref=$2 folder=$3
    if [ ! -d "$folder/.git" ]; then
        log "cloning $url into $folder"
        git clone --no-checkout --quiet "$url" "$folder"
    fi
    if [ "$(git -C "$folder" rev-parse HEAD 2>/dev/null)" != "$(git -C "$folder" rev-parse "$ref^{commit}")" ] \
        || [ -z "$(ls -A "$folder" | grep -v '^.git$' || true)" ]; then
        skip_missing_blobs "$folder" "$ref"
        git -C "$folder" -c advice.detachedHead=false checkout --quiet --force "$ref" 2>/dev/null \
            || die "cannot check out $ref in $folder"
    fi
}

# submodule SUPER PATH OWNER/NAME: SUPER/PATH cloned from the upstream repository
# OWNER/NAME at the commit SUPER's tree pins (not the URL in its .gitmodules).
submodule() {
    local super=$1 path=$2 repo=$3 pin
    pin=$(git -C "$super" ls-tree HEAD "$path" | awk '$1 == "160000" {print $3}')
    [ -n "$pin" ] || die "$super does not pin a submodule at $path"
    if [ "$(git -C "$super/$path" rev-parse HEAD 2>/dev/null || true)" = "$pin" ] \
        && [ "$(git -C "$super/$path" rev-parse --show-toplevel 2>/dev/null)" = "$(cd "$super/$path" && pwd -P)" ]; then
        return 0
    fi
    rm -rf "${super:?}/$path"
    mkdir -p "$super/$path"
    clone_source "$(repo_url "$repo")" "$pin" "$super/$path"
}

# python_env FOLDER PACKAGE...: a virtual environment with those packages; prints its bin.
python_env() {
    local venv=$1; shift
    if [ ! -x "$venv/bin/python" ]; then
        log "creating the build's Python environment in $venv"
        python3 -m venv "$venv"
    fi
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$@" >&2
    printf '%s\n' "$venv/bin"
}

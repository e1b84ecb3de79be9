#!/bin/sh
# Entry point of the kbr image (docker run / apptainer run).
#
#   <image> [hydra overrides...]     -> python /opt/kbr/train.py [hydra overrides...]
#   <image> COMMAND [args...]        -> COMMAND [args...]   (kbr-eval, kbr-aggregate, python, bash, ...)
#
# Relies on neither the working directory (Apptainer keeps the host's) nor a writable HOME (Apptainer
# runs as the host user). Picks the allocator at run time from KBR_ALLOCATOR (kbr/allocator.sh):
#   tcmalloc  preload libtcmalloc_minimal.so.4 (the image's default), jemalloc  libjemalloc.so.2,
#   glibc     nothing preloaded; KBR_ALLOCATOR_LIB names another copy; glibc malloc if absent
# and hands over with exec, so python is the process that SLURM/Docker signals reach.
set -eu

warn() { echo "kbr entrypoint: $*" >&2; }

here=$(CDPATH='' cd -- "$(dirname -- "$0")" && pwd)   # /opt/kbr/docker in the image
root=$(dirname -- "$here")                            # /opt/kbr: train.py, sweeps/, benchmarks/

# One allocator switch for the image and the SLURM launcher (kbr/allocator.sh): a typo stops here.
# The image installs kbr from its wheel (site-packages, no kbr/ under /opt/kbr) and links the
# installed package's allocator.sh next to this script; in a checkout it is the package's own file.
allocator=$here/allocator.sh
[ -f "$allocator" ] || allocator=$root/kbr/allocator.sh
if [ ! -f "$allocator" ]; then
    warn "no allocator.sh: neither $here/allocator.sh (the image's link into the installed package) nor $root/kbr/allocator.sh"
    exit 2
fi
. "$allocator"

# The image's virtual environment first, whatever PATH the container runtime passed in.
if [ -n "${KBR_VENV:-}" ] && [ -d "$KBR_VENV/bin" ]; then
    PATH="$KBR_VENV/bin:$PATH"
    export PATH
fi

# Pretrained weights are cached under HF_HOME/TORCH_HOME (the /cache mount): say so when it is not writable.
check_cache() {
    if [ -n "$1" ] && ! { mkdir -p "$1" 2>/dev/null && [ -w "$1" ]; }; then
        warn "cache folder '$1' is not writable: bind a writable folder to /cache (pretrained weights are stored there)"
    fi
}
check_cache "${HF_HOME:-}"
check_cache "${TORCH_HOME:-}"

# Hydra overrides (key=value, +key=..., ~key) and flags (-m, --cfg ...) go to train.py; a first
# argument that names a command on PATH runs that command.
case "${1-}" in
    "" | -* | +* | ~* | *=*) ;;
    *)
        if command -v "$1" >/dev/null 2>&1; then
            exec "$@"
        fi
        ;;
esac
exec python "$root/train.py" "$@"

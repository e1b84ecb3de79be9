# GPU image for cluster nodes: CUDA PyTorch wheels, the kbr package and its configs.
#
#   docker build -f docker/Dockerfile -t kbr .            # from the repository root
#
# Needs BuildKit (the default builder since Docker 23; DOCKER_BUILDKIT=1 before that): it reads
# docker/Dockerfile.dockerignore and supports COPY --chmod and RUN --mount. Usage, Apptainer and
# SLURM: docker/README.md.
#
# Three stages on one base image: `base` (system, user, venv with the dependencies), `wheel` (builds
# the kbr wheel from pyproject.toml, README.md and kbr/, offline, with the venv's setuptools) and the
# image, which installs that wheel into /opt/venv: kbr, its configs (kbr/conf), split files and
# reference results live in site-packages as for any `pip install`, not in an editable checkout.
#
# Base image and wheel variant (change them together; the tests check that they agree):
# PyTorch 2.14 is built for CUDA 12.6, 13.0 and 13.2. The PyPI wheel is the CUDA 13.0 build, which
# needs an R580 or newer driver. The default here is the cu126 build: it runs on R560+ drivers
# natively and on R525/R535/R550 drivers (still common on clusters) through CUDA minor-version
# compatibility, since its kernels are compiled ahead of time for Volta..Hopper (check with
# `python -c "import torch; print(torch.cuda.get_arch_list())"`), so no PTX JIT is needed.
# Blackwell GPUs (B200, RTX 50xx) need the CUDA 13 build:
#   --build-arg CUDA_IMAGE=nvidia/cuda:<a 13.0 tag>-base-ubuntu24.04 --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu130
# The `base` flavour is enough: the torch wheels bring their own cuBLAS/cuDNN/NCCL as pip packages,
# the `runtime`/`cudnn` flavours would only add a second copy of them. Ubuntu 24.04 provides
# Python 3.12 (tomllib, used below).
#
# Build args are declared here, before the first FROM, with their defaults; each stage that uses one
# names it again (ARG NAME, no value), which takes this default or the --build-arg value.
ARG CUDA_IMAGE=nvidia/cuda:12.6.3-base-ubuntu24.04

# torch is capped at <= 2.14.1 by pyproject.toml; torchvision 0.29.1 is the release paired with it.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu126
ARG TORCH_VERSION=2.14.1
ARG TORCHVISION_VERSION=0.29.1
# Optional-dependency groups of pyproject.toml, comma-separated: "slowtv" for the SlowTV builder
# (pycolmap, yt-dlp; it decodes video with OpenCV's bundled FFmpeg and downloads single video-only
# streams, so no ffmpeg binary is needed); "shards" (the default: LitData, fsspec, s3fs and gcsfs) for
# training from `kbr-prepare shards` folders and s3:// or gs:// URLs, what a cluster without a shared
# file system needs. EXTRAS="" builds the image without them.
ARG EXTRAS="shards"
# Default malloc of the container, switchable at run time with -e KBR_ALLOCATOR=tcmalloc|jemalloc|glibc
# (docker/entrypoint.sh preloads it through kbr/allocator.sh). tcmalloc measured fastest on the CPU
# side of training steps (docker/README.md, Allocator); the image carries only the library it names.
ARG ALLOCATOR=tcmalloc
ARG KBR_UID=1000

# --------------------------------------------------------------------------- base: system, user, dependencies
FROM ${CUDA_IMAGE} AS base
ARG TORCH_INDEX
ARG TORCH_VERSION
ARG TORCHVISION_VERSION
ARG EXTRAS
ARG ALLOCATOR
ARG KBR_UID
ARG DEBIAN_FRONTEND=noninteractive

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    KBR_VENV=/opt/venv \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:${PATH}

# System layer: Python, TLS roots (W&B, weight downloads), the optional allocator. OpenCV is the
# headless build, which needs no libGL/GTK. Packages follow the base image's Ubuntu release.
# hadolint ignore=DL3008
RUN case "${ALLOCATOR}" in tcmalloc) extra=libtcmalloc-minimal4 ;; jemalloc) extra=libjemalloc2 ;; glibc) extra= ;; \
        *) echo "ALLOCATOR must be tcmalloc, jemalloc or glibc, not '${ALLOCATOR}'" >&2; exit 1 ;; esac \
    && apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates ${extra} \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv

# Non-root user with a home (the base image's `ubuntu` user holds uid 1000: it makes room). The
# mount points belong to it so that `docker run` without -v still works.
RUN if id -u ubuntu >/dev/null 2>&1; then userdel --remove ubuntu 2>/dev/null || true; fi \
    && useradd --uid "${KBR_UID}" --user-group --create-home --home-dir /home/kbr --shell /bin/sh kbr \
    && mkdir -p /data /runs /cache \
    && chown "${KBR_UID}:${KBR_UID}" /data /runs /cache

# Dependency layers, before any code: torch first (the largest, changes least), then the rest of
# pyproject.toml's dependencies with torch/torchvision held at the versions above, and its
# build-system requirements (setuptools: the wheel stage builds without a download).
RUN pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}" "torchvision==${TORCHVISION_VERSION}"
COPY pyproject.toml /opt/kbr/pyproject.toml
COPY docker/pyproject_deps.py /opt/kbr/docker/pyproject_deps.py
RUN python /opt/kbr/docker/pyproject_deps.py /opt/kbr/pyproject.toml "${EXTRAS}" > /tmp/requirements.txt \
    && printf 'torch==%s\ntorchvision==%s\n' "${TORCH_VERSION}" "${TORCHVISION_VERSION}" > /tmp/constraints.txt \
    && pip install -r /tmp/requirements.txt -c /tmp/constraints.txt \
    && rm /tmp/requirements.txt /tmp/constraints.txt

# --------------------------------------------------------------------------- wheel: build the package
# Everything the build reads (no setup.py/setup.cfg/MANIFEST.in): pyproject.toml (package data:
# kbr/conf/**/*.yaml, split files, reference results, allocator.sh), README.md (the long
# description) and kbr/. Not the top-level conf/: it is a link to kbr/conf, and COPY would copy the
# link. The in-tree build/ stays in this stage.
FROM base AS wheel
COPY pyproject.toml README.md /src/
COPY kbr /src/kbr
RUN pip wheel --no-deps --no-build-isolation --no-index -w /dist /src

# --------------------------------------------------------------------------- the image
FROM base
ARG ALLOCATOR
ARG KBR_UID

# The package: the wheel of the `wheel` stage, mounted for this step only (no copy of it stays in a
# layer), installed without dependencies (they are in the layers above) and byte-compiled by pip.
# Then /opt/kbr gets the checkout's two links into the package: docker/allocator.sh (what the entry
# point sources) and conf (the checkout's top-level conf/, which benchmarks/ read); and the installed
# configs must compose.
RUN --mount=type=bind,from=wheel,source=/dist,target=/tmp/dist \
    pip install --no-deps --no-index --compile /tmp/dist/kbr-*.whl \
    && pkg=$(cd / && python -c "import kbr, os; print(os.path.dirname(kbr.__file__))") \
    && case "$pkg" in /opt/venv/*) ;; *) echo "kbr imports from $pkg, not from /opt/venv" >&2; exit 1 ;; esac \
    && test -f "$pkg/allocator.sh" && test -f "$pkg/conf/train.yaml" \
    && ln -s "$pkg/allocator.sh" /opt/kbr/docker/allocator.sh \
    && ln -s "$pkg/conf" /opt/kbr/conf \
    && (cd / && kbr-train --cfg job > /dev/null)

# Scripts that run from /opt/kbr, importing kbr from the wheel: train.py (the entry point's default
# command, the sweeps' program), sweeps/, benchmarks/, the docker/ helpers.
COPY train.py /opt/kbr/
COPY sweeps /opt/kbr/sweeps
COPY benchmarks /opt/kbr/benchmarks
COPY docker/prefetch_weights.py /opt/kbr/docker/prefetch_weights.py
COPY --chmod=0755 docker/entrypoint.sh /opt/kbr/docker/entrypoint.sh

# Mounts: datasets, runs (results, checkpoints, offline W&B), caches (pretrained weights, W&B).
ENV KBR_DATA_DIR=/data \
    KBR_LOG_DIR=/runs \
    HF_HOME=/cache/huggingface \
    TORCH_HOME=/cache/torch \
    WANDB_CACHE_DIR=/cache/wandb \
    WANDB_CONFIG_DIR=/cache/wandb/config \
    WANDB_DATA_DIR=/cache/wandb/data \
    KBR_ALLOCATOR=${ALLOCATOR}
VOLUME ["/data", "/runs", "/cache"]

USER ${KBR_UID}:${KBR_UID}
WORKDIR /runs
# Absolute path: `apptainer run` starts in the host's working directory, as the host user.
ENTRYPOINT ["/opt/kbr/docker/entrypoint.sh"]
CMD []

# GPU image for cluster nodes: CUDA-enabled PyTorch wheels, the package, its configs.
FROM python:3.11-slim
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
RUN apt-get update && apt-get install -y --no-install-recommends git libgl1 libglib2.0-0 ffmpeg \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/kbr
COPY pyproject.toml README.md ./
COPY kbr kbr
COPY conf conf
COPY sweeps sweeps
COPY train.py ./
RUN pip install "torch==2.14.1" "torchvision==0.29.1" && pip install -e ".[slurm]"
# Data and outputs are mounted: -v /data:/data -v /runs:/runs
ENV KBR_DATA_DIR=/data KBR_LOG_DIR=/runs
ENTRYPOINT ["python", "train.py"]

# The bevpf console in a CUDA-capable image: `docker build -t bevpf .`, then
#   docker run --gpus all -p 8080:8080 -v bevpf-cache:/var/cache/bevpf bevpf
# opens the built-in demo at http://localhost:8080 (the demo world is generated into the volume on the
# first start). Another log: append console arguments, e.g.
#   docker run --gpus all -p 8080:8080 -v /data:/data bevpf \
#       bevpf console --host 0.0.0.0 --device auto --log /data/run1.bag --map /data/ortho.tif \
#       --model /opt/bevpf/models/lite_demo.pt --set filter.tau_s=0.05
#
# CUDA: the PyPI wheel of torch==2.14.1 (pinned in pyproject.toml) is the CUDA 13 build and brings its
# CUDA runtime, cuDNN and cuBLAS as pip packages, so the base image needs no CUDA toolkit: the host's
# NVIDIA driver (>= 580, CUDA 13) is mounted by the NVIDIA container runtime. Without a GPU the console
# runs on the CPU (--device auto).
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility \
    BEVPF_CACHE=/var/cache/bevpf

# libgomp: OpenMP for opencv and numpy's BLAS; libglib: opencv-python-headless.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

# torch first, in its own layer (the largest download; the same pins as pyproject.toml).
RUN pip install torch==2.14.1 torchvision==0.29.1

WORKDIR /opt/bevpf
COPY pyproject.toml README.md ./
COPY bevpf_core/ bevpf_core/
COPY app/ app/
COPY configs/ configs/
COPY web_assets/ web_assets/
COPY models/ models/
# Editable: the app finds configs/, web_assets/ and models/ beside its source (app/paths.py).
RUN pip install -e .

VOLUME /var/cache/bevpf
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=600s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/api/health', timeout=4)"
CMD ["bevpf", "console", "--host", "0.0.0.0", "--port", "8080", "--device", "auto"]
